"""PyTorch export of VAM / ACVS: JAX and the PyTorch port agree numerically, the
round trip is bit-exact, loading is strict, bf16 exports are bf16, bad inputs are named.

Every parameter of the tiny models is randomised (the zero-initialised ψ_D/ψ_6D and
reward-head output layers included), so no term can hide behind a zero.
"""

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from typing import cast

import jax
import ml_dtypes
import numpy as np
import pytest
import torch
from diffusers.models.transformers.transformer_wan import WanTransformer3DModel
from numerics import assert_fp32_close
from safetensors.torch import load_file, save_file
from tiny_models import nonzero_params

from tau0_jax.base.canvas import norm_table
from tau0_jax.base.context import Context
from tau0_jax.configs import ACVSConfig, VAMConfig, to_dict
from tau0_jax.convert import safetensors_io as st
from tau0_jax.convert import wan as wan_convert
from tau0_jax.export import torch_export as te
from tau0_jax.inference import vam as vam_inference
from tau0_jax.models import acvs, reward_head, vam, wan
from tau0_jax.models import params as P
from tau0_jax.torch_models import from_pretrained, layout
from tau0_jax.torch_models.action_branch import ActionBranch
from tau0_jax.torch_models.acvs import ActionConditioning, Tau0ACVS
from tau0_jax.torch_models.normalization import Normalizer
from tau0_jax.torch_models.vam import Tau0VAM

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
VAM_CFG, ACVS_CFG = VAMConfig.tiny(), ACVSConfig.tiny()
B, H, W = 2, 4, 8  # 2 views of 4x4 latents side by side
torch.set_num_threads(1)


# jit-compiled JAX references (cfg is static: frozen, hashable)
vam_forward = jax.jit(vam.forward, static_argnums=0)
acvs_forward = jax.jit(acvs.forward, static_argnums=0)
wan_forward = jax.jit(wan.forward, static_argnums=0)
sample_actions = jax.jit(vam_inference.sample_actions, static_argnames=("num_steps", "shift"))


def close(torch_out, jax_out, tol=1e-4):
    ref = np.asarray(jax_out)
    err = np.abs(np.asarray(torch_out, np.float32) - ref).max()
    assert err <= tol * np.abs(ref).max(), f"max error {err:.3g} vs output magnitude {np.abs(ref).max():.3g}"
    return err / np.abs(ref).max()


def wan_from_config(config) -> WanTransformer3DModel:
    """`WanTransformer3DModel.from_config`, the model alone. diffusers annotates `load_config`
    and `from_config` as returning (result, unused kwargs) pairs, which they return only with
    `return_unused_kwargs=True`."""
    model = WanTransformer3DModel.from_config(cast(dict, config))
    assert isinstance(model, WanTransformer3DModel)
    return model


def t(x):
    return torch.from_numpy(np.ascontiguousarray(np.asarray(x)))


def to_torch_latents(x):  # [B, T, H, W, C] -> diffusers [B, C, T, H, W]
    return t(x).permute(0, 4, 1, 2, 3)


def to_jax_latents(x):
    return x.permute(0, 2, 3, 4, 1).float().numpy()


def bitwise_equal(a, b) -> bool:
    fa, fb = P.flatten(a), P.flatten(b)
    return set(fa) == set(fb) and all(
        np.asarray(fa[k]).dtype == np.asarray(fb[k]).dtype and np.array_equal(np.asarray(fa[k]), np.asarray(fb[k]))
        for k in fa
    )


@pytest.fixture(scope="module")
def inputs():
    rng = np.random.default_rng(0)
    c = VAM_CFG.video.in_channels
    u_future = rng.uniform(0.05, 1.0, (B, 2))
    return {
        "latents": rng.standard_normal((B, 4, H, W, c)).astype(np.float32),
        "u_z": np.concatenate([np.zeros((B, 2)), u_future], 1).astype(np.float32),
        "text": rng.standard_normal((B, 5, VAM_CFG.video.text_dim)).astype(np.float32),
        "view_mask": np.array([[1, 1], [1, 0]], np.float32),
        "rng": rng,
    }


@pytest.fixture(scope="module")
def vam_export(tmp_path_factory):
    params = nonzero_params(jax.jit(vam.init_params, static_argnums=0)(VAM_CFG, jax.random.key(0)), 1)
    out = te.export_params(tmp_path_factory.mktemp("vam") / "export", "vam", VAM_CFG, params)
    return params, out, from_pretrained(out)


@pytest.fixture(scope="module")
def acvs_export(tmp_path_factory):
    init = jax.jit(acvs.init_params, static_argnums=0)(ACVS_CFG, jax.random.key(0))
    zero_at_init = {k for k, x in P.flatten(init).items() if not np.any(np.asarray(x))}
    assert {"action_cond/psi_d_2/kernel", "action_cond/psi_6d_2/kernel", "reward_head/head/head/kernel"} <= zero_at_init
    params = nonzero_params(init, 2)
    assert all(np.all(np.asarray(x) != 0) for x in jax.tree.leaves(params))
    out = te.export_params(tmp_path_factory.mktemp("acvs") / "export", "acvs", ACVS_CFG, params)
    return params, out, from_pretrained(out)


# ----------------------------------------------------------------------------------------
# Numerics: JAX vs PyTorch (fp32)
# ----------------------------------------------------------------------------------------


def _vam_action_inputs(rng, candidates=None):
    a = VAM_CFG.action
    lead = (B,) if candidates is None else (B, candidates)
    return {
        "actions": rng.standard_normal((*lead, a.horizon, a.action_dim)).astype(np.float32),
        "u_a": rng.uniform(0.05, 1.0, lead).astype(np.float32),
        "state": rng.standard_normal((B, a.state_dim)).astype(np.float32),
        "state_mask": np.array([[1, 1, 0, 1], [1, 0, 1, 1]], np.float32),
    }


def test_vam_velocities_match_jax(vam_export, inputs):
    params, _, model = vam_export
    assert isinstance(model, Tau0VAM)
    x = inputs
    a = _vam_action_inputs(np.random.default_rng(1))
    v_z, v_a = vam_forward(
        VAM_CFG,
        params,
        x["latents"],
        x["u_z"],
        x["text"],
        a["actions"],
        a["u_a"],
        a["state"],
        a["state_mask"],
        view_mask=x["view_mask"],
    )
    with torch.no_grad():
        tz, ta = model(
            to_torch_latents(x["latents"]),
            t(x["u_z"]),
            t(x["text"]),
            t(a["actions"]),
            t(a["u_a"]),
            t(a["state"]),
            t(a["state_mask"]),
            view_mask=t(x["view_mask"]),
        )
    assert tz.shape == (B, VAM_CFG.video.out_channels, 4, H, W) and ta.dtype == torch.float32
    close(to_jax_latents(tz), v_z)
    close(ta.numpy(), v_a)


def test_vam_action_only_sampling_matches_jax(vam_export, inputs):
    params, _, model = vam_export
    x, rng = inputs, np.random.default_rng(2)
    a = _vam_action_inputs(rng, candidates=3)
    action_noise = rng.standard_normal(a["actions"].shape).astype(np.float32)
    future_noise = rng.standard_normal((B, 2, H, W, VAM_CFG.video.in_channels)).astype(np.float32)
    action_mask = np.ones(action_noise.shape[:1] + action_noise.shape[2:], np.float32)  # [B, H_a, A]
    action_mask[..., -1] = 0  # a dim the embodiment lacks stays 0
    context_latents = x["latents"][:, : VAM_CFG.n_context]
    ctx = Context(context_latents, x["text"], a["state"], a["state_mask"], x["view_mask"], action_mask)
    kw = {"num_steps": 4, "shift": 5.0}
    ref = sample_actions(vam.VAM(VAM_CFG, params), ctx, action_noise, future_noise, **kw)
    torch_ctx = Context(
        to_torch_latents(context_latents),
        t(x["text"]),
        t(a["state"]),
        t(a["state_mask"]),
        t(x["view_mask"]),
        t(action_mask),
    )
    out = model.sample_actions(torch_ctx, t(action_noise), to_torch_latents(future_noise), **kw)
    assert out.shape == action_noise.shape and np.all(out.numpy()[..., -1] == 0)
    close(out.numpy(), ref)
    assert np.abs(np.asarray(ref) - action_noise).max() > 0.1  # the sampler really moved


def test_acvs_velocities_match_jax(acvs_export, inputs):
    params, _, model = acvs_export
    assert isinstance(model, Tau0ACVS)
    x, rng = inputs, np.random.default_rng(3)
    shape = (B, ACVS_CFG.action_horizon, ACVS_CFG.action_dim)
    actions = rng.standard_normal(shape).astype(np.float32)
    action_mask = (rng.uniform(size=shape) > 0.2).astype(np.float32)
    rewards = rng.standard_normal((B, ACVS_CFG.action_horizon)).astype(np.float32)
    u_r = rng.uniform(0.05, 1.0, (B,)).astype(np.float32)
    v_z, v_r = acvs_forward(
        ACVS_CFG,
        params,
        x["latents"],
        x["u_z"],
        x["text"],
        actions,
        action_mask,
        rewards,
        u_r,
        view_mask=x["view_mask"],
    )
    with torch.no_grad():
        tz, tr = model(
            to_torch_latents(x["latents"]),
            t(x["u_z"]),
            t(x["text"]),
            t(actions),
            t(action_mask),
            t(rewards),
            t(u_r),
            view_mask=t(x["view_mask"]),
        )
    close(to_jax_latents(tz), v_z)
    close(tr.numpy(), v_r)


def test_transformer_dir_is_a_plain_diffusers_model(vam_export, inputs, tmp_path):
    """OUT/transformer loads with WanTransformer3DModel.from_pretrained (also sharded) and its
    own forward equals wan.forward of params["video"]."""
    params, _, _ = vam_export
    out = te.export_params(tmp_path / "sharded", "vam", VAM_CFG, params, max_shard_bytes=20_000)
    files = sorted(p.name for p in (out / "transformer").iterdir())
    assert "diffusion_pytorch_model.safetensors.index.json" in files and len(files) > 3, files
    model = WanTransformer3DModel.from_pretrained(str(out / "transformer")).eval()
    x = inputs
    text = np.pad(x["text"], ((0, 0), (0, VAM_CFG.video.text_len - x["text"].shape[1]), (0, 0)))
    hw = H * W // 4  # tokens per latent frame
    with torch.no_grad():
        v = model(to_torch_latents(x["latents"]), t(1000.0 * np.repeat(x["u_z"], hw, axis=1)), t(text)).sample
    close(to_jax_latents(v), wan_forward(VAM_CFG.video, params["video"], x["latents"], x["u_z"], x["text"]))


def test_robot_box_needs_no_jax(vam_export, inputs, tmp_path):
    """A fresh interpreter where `import jax` fails loads the export and samples actions."""
    _, out, model = vam_export
    x = inputs
    a = _vam_action_inputs(np.random.default_rng(4), candidates=2)
    future = np.random.default_rng(5).standard_normal((B, 2, H, W, VAM_CFG.video.in_channels)).astype(np.float32)
    args = {
        "ctx": to_torch_latents(x["latents"][:, :2]),
        "text": t(x["text"]),
        "state": t(a["state"]),
        "state_mask": t(a["state_mask"]),
        "noise": t(a["actions"]),
        "future": to_torch_latents(future),
    }
    save_file({k: v.contiguous() for k, v in args.items()}, str(tmp_path / "inputs.safetensors"))
    script = (
        "import sys; sys.modules['jax'] = None; sys.modules['flax'] = None\n"
        "import torch; from safetensors.torch import load_file, save_file\n"
        "from tau0_jax.base.context import Context\n"
        "from tau0_jax.torch_models import from_pretrained\n"
        f"m = from_pretrained({str(out)!r}); i = load_file({str(tmp_path / 'inputs.safetensors')!r})\n"
        "ctx = Context(i['ctx'], i['text'], i['state'], i['state_mask'])\n"
        "a = m.sample_actions(ctx, i['noise'], i['future'], num_steps=3)\n"
        f"save_file({{'a': a}}, {str(tmp_path / 'out.safetensors')!r})\n"
        "assert not [k for k in sys.modules if k.split('.')[0] in ('jax', 'flax', 'orbax') and sys.modules[k]]\n"
    )
    env = {**os.environ, "PYTHONPATH": REPO}
    res = subprocess.run(
        [sys.executable, "-c", script],
        cwd=tmp_path,
        env=env,
        check=False,  # the return code is asserted below, with the stderr
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    got = load_file(str(tmp_path / "out.safetensors"))["a"]
    ctx = Context(args["ctx"], args["text"], args["state"], args["state_mask"])
    want = model.sample_actions(ctx, args["noise"], args["future"], num_steps=3)
    # another interpreter may pick other thread counts and kernels, so torch's CPU reductions
    # associate differently: depth = the widest contraction (64) x 2 layers x 3 sampler steps
    assert_fp32_close(got.numpy(), want.numpy(), depth=64 * 2 * 3)


# ----------------------------------------------------------------------------------------
# Round trips and strict loading
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["vam", "acvs"])
def test_jax_torch_jax_is_bit_exact(kind, vam_export, acvs_export, tmp_path):
    params, out, model = vam_export if kind == "vam" else acvs_export
    assert bitwise_equal(te.load_export(out).params, params)
    # through the PyTorch modules: load, save_pretrained (as after fine-tuning), read back
    model.save_pretrained(tmp_path / "from_torch")
    back = te.load_export(tmp_path / "from_torch", kind=kind)
    assert back.kind == kind and back.model_config == (VAM_CFG if kind == "vam" else ACVS_CFG)
    assert bitwise_equal(back.params, params)
    # and into an orbax checkpoint that train.init_from reads
    from tau0_jax.train.checkpoint import restore_params

    ckpt = te.import_to_orbax(tmp_path / "from_torch", tmp_path / "orbax")
    task_module = vam if kind == "vam" else acvs
    abstract = P.abstract_params(task_module.init_boxed, back.model_config)
    assert bitwise_equal(restore_params(ckpt, abstract), params)


def test_torch_loading_is_strict(vam_export, acvs_export, tmp_path):
    _, vout, _ = vam_export
    _, aout, _ = acvs_export
    v, a = layout.read_config(vout)["model_config"], layout.read_config(aout)["model_config"]
    d = VAM_CFG.video.dim
    modules = {
        vout / "transformer": wan_from_config(WanTransformer3DModel.load_config(vout / "transformer")),
        vout / "action_branch": ActionBranch(v["action"], num_layers=VAM_CFG.video.num_layers, context_dim=d),
        aout / "action_conditioning": ActionConditioning(
            2 * ACVS_CFG.actions_per_frame * ACVS_CFG.action_dim,
            ACVS_CFG.video.dim,
            a["psi_d_hidden"],
            a["psi_6d_hidden"],
        ),
        aout / "reward_head": wan_from_config(WanTransformer3DModel.load_config(aout / "reward_head")),
    }
    for directory, module in modules.items():
        tensors = layout.read_tensors(directory)
        assert set(tensors) == set(module.state_dict()), directory
        result = module.load_state_dict(tensors, strict=True)
        assert not result.missing_keys and not result.unexpected_keys
    # one extra tensor, one missing tensor: named in the error
    broken = tmp_path / "broken"
    shutil.copytree(vout, broken)
    file = broken / "action_branch" / "model.safetensors"
    tensors = load_file(str(file))
    tensors["blocks.0.extra.weight"] = torch.zeros(1)
    del tensors["blocks.1.cross_attn.norm_k.weight"]
    save_file(tensors, str(file))
    with pytest.raises(
        layout.ExportFormatError,
        match=r"(?s)missing: blocks\.1\.cross_attn\.norm_k\.weight.*"
        r"unexpected: blocks\.0\.extra\.weight",
    ):
        from_pretrained(broken)
    with pytest.raises(te.ExportError, match=r"(?s)action_branch.*missing: blocks\.1\.cross_attn\.norm_k\.weight"):
        te.load_export(broken)


def test_bfloat16_export(vam_export, acvs_export, inputs, tmp_path):
    params, _, _ = acvs_export
    out = te.export_params(tmp_path / "bf16", "acvs", ACVS_CFG, params, dtype="bfloat16")
    for comp in layout.COMPONENTS["acvs"].values():
        for f in (out / comp).glob("*.safetensors"):
            header, _ = st.read_header(f)
            assert {v["dtype"] for v in header.values()} == {"BF16"}, f
    model = from_pretrained(out)
    assert layout.read_config(out)["dtype"] == "bfloat16"
    for name, p in model.transformer.named_parameters():
        assert p.dtype == (torch.float32 if layout.keep_in_fp32(model.transformer, name) else torch.bfloat16), name
    assert model.action_cond.psi_d_0.weight.dtype == torch.bfloat16
    x, rng = inputs, np.random.default_rng(6)
    shape = (B, ACVS_CFG.action_horizon, ACVS_CFG.action_dim)
    actions, mask = rng.standard_normal(shape).astype(np.float32), np.ones(shape, np.float32)
    rewards, u_r = rng.standard_normal((B, ACVS_CFG.action_horizon)).astype(np.float32), np.full((B,), 0.5, np.float32)
    v_z, v_r = acvs_forward(ACVS_CFG, params, x["latents"], x["u_z"], x["text"], actions, mask, rewards, u_r)
    with torch.no_grad():
        tz, tr = model(
            to_torch_latents(x["latents"]), t(x["u_z"]), t(x["text"]), t(actions), t(mask), t(rewards), t(u_r)
        )
    err_z, err_r = close(to_jax_latents(tz), v_z, tol=5e-2), close(tr.numpy(), v_r, tol=5e-2)
    assert max(err_z, err_r) > 1e-4  # it really ran in bf16 (fp32 agrees to ~1e-6)
    # bf16 back to JAX: the bf16-rounded values, in the config's fp32 param dtype
    rounded = jax.tree.map(lambda p: np.asarray(p).astype(ml_dtypes.bfloat16).astype(np.float32), params)
    assert bitwise_equal(te.load_export(out).params, rounded)
    # VAM too: the action branch tensors are bf16 and its sampler runs
    vparams, _, _ = vam_export
    vout = te.export_params(tmp_path / "vam_bf16", "vam", VAM_CFG, vparams, dtype="bfloat16")
    vmodel = from_pretrained(vout)
    assert all(p.dtype == torch.bfloat16 for p in vmodel.action.parameters())
    a = _vam_action_inputs(rng)
    v_z, v_a = vam_forward(
        VAM_CFG, vparams, x["latents"], x["u_z"], x["text"], a["actions"], a["u_a"], a["state"], a["state_mask"]
    )
    with torch.no_grad():
        _, ta = vmodel(
            to_torch_latents(x["latents"]),
            t(x["u_z"]),
            t(x["text"]),
            t(a["actions"]),
            t(a["u_a"]),
            t(a["state"]),
            t(a["state_mask"]),
        )
    close(ta.numpy(), v_a, tol=5e-2)


def test_wrong_kind_and_mismatched_config_are_named(vam_export, acvs_export, tmp_path):
    _, vout, _ = vam_export
    _, aout, _ = acvs_export
    with pytest.raises(layout.ExportFormatError, match="holds a 'vam' model, not a 'acvs' model"):
        Tau0ACVS.from_pretrained(vout)
    with pytest.raises(layout.ExportFormatError, match="holds a 'acvs' model, not a 'vam' model"):
        te.load_export(aout, kind="vam")

    def edited(name, edit):
        d = tmp_path / name
        shutil.copytree(vout, d)
        cfg = json.loads((d / layout.CONFIG_FILE).read_text())
        edit(cfg["model_config"])
        (d / layout.CONFIG_FILE).write_text(json.dumps(cfg))
        return d

    layers = edited("layers", lambda m: m["video"].update(num_layers=3))
    with pytest.raises(
        layout.ExportFormatError,
        match=r"transformer/config.json does not match.*num_layers: "
        r"config.json 2 vs tau0_config.json 3",
    ):
        from_pretrained(layers)
    with pytest.raises(layout.ExportFormatError, match=r"num_layers: config\.json 2 vs tau0_config\.json 3"):
        te.load_export(layers)
    ffn = edited("ffn", lambda m: m["action"].update(ffn_dim=48))
    with pytest.raises(
        layout.ExportFormatError, match=r"mis-shaped: blocks\.0\.ffn_0\.bias: \(32,\) \(model \(48,\)\)"
    ):
        from_pretrained(ffn)
    with pytest.raises(te.ExportError, match=r"mis-shaped: blocks\.0\.ffn_0\.bias: \(32,\) \(config \(48,\)\)"):
        te.load_export(ffn)


# ----------------------------------------------------------------------------------------
# The CLI on real training checkpoints (tau0_jax.train.checkpoint.Checkpointer)
# ----------------------------------------------------------------------------------------


def _train_state(kind, model_cfg, params=None, data=None):
    """(experiment config dict, train state at step 7) as the training loop holds them."""
    from tau0_jax.configs import ExperimentConfig, TrainConfig
    from tau0_jax.models import sharding
    from tau0_jax.train import state as S

    assert model_cfg.kind == kind
    cfg = ExperimentConfig(
        model=model_cfg,
        train=TrainConfig(steps=10, global_batch=2),
        **({"data_source": "loader", "data": data} if data is not None else {}),
    )
    mesh = sharding.make_mesh(sharding.MeshConfig(1, 2, 1), jax.devices()[:2])
    state = S.init_state(cfg, mesh)
    if params is not None:
        state = S.replace_params(state, jax.device_put(params, jax.tree.map(lambda x: x.sharding, state.params)))
    return to_dict(cfg), dataclasses.replace(state, step=state.step + 7)


def _save(run_dir, config: dict, state, stats=None):
    """A checkpoint written by the training code's Checkpointer (train state + data state + config + stats)."""
    from tau0_jax.train.checkpoint import Checkpointer

    ckpt = Checkpointer(run_dir / "checkpoints", async_checkpointing=False)
    ckpt.save(state, data_state={"next_batch": 7}, config=config, stats=stats or {})
    ckpt.close()
    return run_dir


def _stats():
    from tau0_jax.base.schema import ACTION_DIM, DIM_NAMES

    table = {
        "mean": np.linspace(-1, 1, ACTION_DIM).tolist(),
        "std": np.linspace(0.1, 2, ACTION_DIM).tolist(),
        "q01": np.linspace(-3, -1, ACTION_DIM).tolist(),
        "q99": [2.0] * ACTION_DIM,
        "count": [10] * ACTION_DIM,
    }
    return {
        "shard_sets": ["/data/robot"],
        "stats": {
            "schema_version": 1,
            "dim_names": list(DIM_NAMES),
            "embodiments": {"franka_dual": {"action": table, "state": table}},
        },
    }


@pytest.mark.parametrize("mode", ["mean_std", "quantile"])
def test_robot_side_normalisation_matches_the_loader(vam_export, tmp_path, mode):
    params, _, _ = vam_export
    out = te.export_params(tmp_path / "n", "vam", VAM_CFG, params, stats=_stats(), normalization=mode)
    norm = Normalizer.from_export(out, "franka_dual")
    # the table the loader normalises these statistics with (what training saw)
    table = norm_table(_stats()["stats"], mode)
    x = np.random.default_rng(7).standard_normal((3, 37)).astype(np.float32)
    for kind in ("action", "state"):
        shift, scale = table["franka_dual"][kind]
        np.testing.assert_array_equal(norm.normalize(t(x), kind).numpy(), ((x - shift) / scale).astype(np.float32))
        torch.testing.assert_close(norm.unnormalize(norm.normalize(t(x), kind), kind), t(x))
    with pytest.raises(layout.ExportFormatError, match="no statistics for embodiment 'umi'"):
        Normalizer.from_export(out, "umi")
    plain = te.export_params(tmp_path / "plain", "vam", VAM_CFG, params)  # synthetic training: none stored
    with pytest.raises(layout.ExportFormatError, match="no normalisation statistics"):
        Normalizer.from_export(plain, "franka_dual")


@pytest.mark.slow
def test_cli_exports_a_training_checkpoint(vam_export, inputs, tmp_path, capsys):
    from tau0_jax.commands.cli import main
    from tau0_jax.configs import LoaderConfig

    params, _, _ = vam_export
    config, state = _train_state("vam", VAM_CFG, params, data=LoaderConfig(normalization="quantile"))
    run = _save(tmp_path / "run", config, state, stats=_stats())
    assert main(["export-torch", "--checkpoint", str(run), "--out", str(tmp_path / "out"), "--set", "kind=vam"]) == 0
    assert "export-torch" in capsys.readouterr().err  # the progress bar
    cfg = layout.read_config(tmp_path / "out", expected_kind="vam")
    assert cfg["source"]["step"] == 7 and cfg["model_config"] == to_dict(VAM_CFG)
    assert cfg["normalization"]["mode"] == "quantile" and cfg["normalization"]["stats"] == _stats()
    assert cfg["action_schema"]["embodiments"]["umi"]["slots"] == {
        "left_ee_pos": 3,
        "left_ee_quat": 4,
        "left_gripper": 1,
    }
    assert bitwise_equal(te.load_export(tmp_path / "out").params, params)

    # wrong kinds and mismatched configs, each named: one line by default, the exception with --debug
    capsys.readouterr()
    assert main(["export-torch", "--checkpoint", str(run), "--out", str(tmp_path / "x"), "--kind", "acvs"]) == 2
    *before, line = capsys.readouterr().err.strip().splitlines()  # the old flag warns, the config is printed
    assert any("--kind is deprecated, use --set kind=acvs" in b for b in before), before
    assert any(b.strip() == 'kind="acvs"' for b in before), before
    assert line.startswith("tau0 export-torch: error: ExportError: ") and "not the requested 'acvs'" in line
    with pytest.raises(te.ExportError, match="kind 'vam', not the requested 'acvs'"):
        main(["export-torch", "--debug", "--checkpoint", str(run), "--out", str(tmp_path / "x"), "--set", "kind=acvs"])
    from tau0_jax.configs import MLPConfig

    mlp_run = _save(tmp_path / "mlp", *_train_state("mlp", MLPConfig(features=4, hidden=8)))
    with pytest.raises(te.ExportError, match=r"kind 'mlp'; export-torch exports \['vam', 'acvs'\]"):
        main(["export-torch", "--debug", "--checkpoint", str(mlp_run), "--out", str(tmp_path / "x")])
    config["model"]["action"]["ffn_dim"] = 48  # the config no longer describes the params
    bad = _save(tmp_path / "bad", config, state)
    with pytest.raises(
        te.ExportError,
        match=r"(?s)do not match the checkpoint's VAMConfig \(vam\) config.*"
        r"action/blocks/ffn_0/bias: checkpoint \(2, 32\) vs config \(2, 48\)",
    ):
        main(["export-torch", "--debug", "--checkpoint", str(bad / "checkpoints" / "7"), "--out", str(tmp_path / "x")])
    wan_dir = wan_convert.save_params(tmp_path / "wan", params["video"], VAM_CFG.video)
    with pytest.raises(te.ExportError, match="converted WanConfig params checkpoint"):
        main(["export-torch", "--debug", "--checkpoint", str(wan_dir), "--out", str(tmp_path / "x")])


@pytest.mark.parametrize("kind", ["vam", "acvs"])
def test_5b_export_names_and_shapes_fit_the_torch_modules(kind):
    """At the real sizes (abstract JAX params, PyTorch modules on the meta device: nothing
    allocated) every exported name and shape is exactly what the PyTorch side loads."""
    cfg = VAMConfig.tau0_5p5b() if kind == "vam" else ACVSConfig.tau0_5b()
    abstract = P.abstract_params((vam if kind == "vam" else acvs).init_boxed, cfg)
    assert P.count(abstract["video"]) == 4_999_787_712

    def expected_of(tree):
        rows = te._rule(tree)
        layers = {p: x.shape[0] for p, x in P.flatten(tree).items() if p.startswith("blocks/")}
        return {
            name.format(i=i): shape
            for path, name, per_block, _, shape in rows
            for i in (range(layers[path]) if per_block else [None])
        }

    with torch.device("meta"):
        wan_models = {"transformer": (cfg.video, wan_from_config(te.diffusers_config(cfg.video)))}
        if isinstance(cfg, VAMConfig):
            a = to_dict(cfg.action)
            own = {"action": ActionBranch(a, num_layers=cfg.video.num_layers, context_dim=cfg.video.dim)}
        else:
            rcfg = reward_head.dit_config(cfg)
            wan_models["reward_head"] = (rcfg, wan_from_config(te.diffusers_config(rcfg)))
            own = {
                "action_cond": ActionConditioning(
                    2 * cfg.actions_per_frame * cfg.action_dim, cfg.video.dim, cfg.psi_d_hidden, cfg.psi_6d_hidden
                )
            }
    for comp, (wcfg, model) in wan_models.items():  # the convert.wan table's own key/shape check
        wan_convert._check_keys(model.state_dict(), wcfg, "diffusers", P.flatten(abstract[te._WAN_TREES[comp]]))
    for tree, module in own.items():
        got = {k: tuple(v.shape) for k, v in module.state_dict().items()}
        assert got == expected_of(abstract[tree])
