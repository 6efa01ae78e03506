"""The source rules (docs/data.md "Supervision masks per source") on hand-made availability patterns."""

import numpy as np
import pytest

from tau0_jax.base.masks import SOURCE_RULES, supervision_masks, zero_unmasked

T, NC, V, S, A, HA = 4, 2, 3, 6, 6, 5
UMI_A = np.array([1, 1, 1, 0, 0, 0], bool)  # ee pose + gripper dims of a toy 6-dim vector
UMI_S = UMI_A.copy()


def _masks(source, weight=1.0, views=(1, 0, 1)):
    return supervision_masks(
        source,
        n_context=NC,
        num_frames=T,
        view_present=np.array(views),
        state_present=np.ones(S),
        action_observed=np.ones((HA, A)),
        reward_labelled=np.array([1, 1, 1, 0, 0]),
        umi_action_slots=UMI_A,
        umi_state_slots=UMI_S,
        umi_action_weight=weight,
    )


def test_video_mask_is_future_frames_of_present_views():
    for source in SOURCE_RULES:
        m = _masks(source)
        expect = np.zeros((T, V), np.float32)
        expect[NC:, [0, 2]] = 1
        np.testing.assert_array_equal(m["video_mask"], expect)
        np.testing.assert_array_equal(m["view_mask"], [1, 0, 1])


def test_robot_supervises_everything_observed():
    m = _masks("robot")
    assert m["action_loss_mask"].sum() == HA * A and m["action_mask"].sum() == HA * A
    assert m["state_mask"].sum() == S
    np.testing.assert_array_equal(m["reward_mask"], [1, 1, 1, 0, 0])


def test_umi_only_device_slots_with_weight():
    m = _masks("umi", weight=0.25)
    np.testing.assert_array_equal(m["action_loss_mask"], np.tile(UMI_A * 0.25, (HA, 1)))
    np.testing.assert_array_equal(m["action_mask"], np.tile(UMI_A.astype(np.float32), (HA, 1)))
    np.testing.assert_array_equal(m["state_mask"], UMI_S.astype(np.float32))
    assert m["reward_mask"].sum() == 0


def test_ego_is_video_only():
    m = _masks("ego")
    for k in ("action_mask", "action_loss_mask", "state_mask", "reward_mask"):
        assert m[k].sum() == 0, k
    assert m["video_mask"].sum() == (T - NC) * 2


def test_failure_never_a_vam_target_but_live_input_and_reward():
    m = _masks("failure")
    assert m["action_loss_mask"].sum() == 0
    assert m["action_mask"].sum() == HA * A
    np.testing.assert_array_equal(m["reward_mask"], [1, 1, 1, 0, 0])


def test_rules_never_invent_supervision():
    m = supervision_masks(
        "robot",
        n_context=NC,
        num_frames=T,
        view_present=np.zeros(V),
        state_present=np.zeros(S),
        action_observed=np.zeros((HA, A)),
        reward_labelled=np.zeros(HA),
        umi_action_slots=UMI_A,
        umi_state_slots=UMI_S,
    )
    assert all(v.sum() == 0 for v in m.values())


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown source 'sim'"):
        _masks("sim")
    with pytest.raises(ValueError, match="umi_action_weight"):
        _masks("umi", weight=0.0)


def test_zero_unmasked_zeros_missing_views_and_dims():
    rng = np.random.default_rng(0)
    m = _masks("umi")
    sample = {
        "latents": rng.normal(size=(T, 2, V * 3, 4)).astype(np.float32),
        "actions": rng.normal(size=(HA, A)).astype(np.float32),
        "state": rng.normal(size=(S,)).astype(np.float32),
        "rewards": rng.normal(size=(HA,)).astype(np.float32),
        **m,
    }
    ref = {k: v.copy() for k, v in sample.items()}
    zero_unmasked(sample, views=V)
    assert np.all(sample["latents"][:, :, 3:6] == 0)
    np.testing.assert_array_equal(sample["latents"][:, :, :3], ref["latents"][:, :, :3])
    np.testing.assert_array_equal(sample["latents"][:, :, 6:], ref["latents"][:, :, 6:])
    assert np.all(sample["actions"][:, 3:] == 0)
    np.testing.assert_array_equal(sample["actions"][:, :3], ref["actions"][:, :3])
    assert np.all(sample["rewards"] == 0)  # UMI: no reward supervision
    np.testing.assert_array_equal(sample["state"][:3], ref["state"][:3])
