"""The per-decision oracle of `tau0 eval --set oracle=true`: the true outcome of every candidate chunk.

At each decision of a policy whose record lists its candidates (`VAMPolicy`:
`candidate_actions`, and `lar_actions` when LAR ran), before any action runs:

    snap = sim.snapshot()
    for each candidate chunk: run its first `execute` actions (no rendering), then the
        long-run measure from where they left the simulator; sim.restore(snap)

The candidates are the N proposals (proposal 0 is the plain sample: its noises are those of
N = 1, `VAMPolicy.noises`), the LAR chunk when LAR ran, any chunks of the record's
`extra_actions` {label: chunk} (chunks a study wants judged beside the proposals, e.g. the
decision bank's LAR variants; never executed), and the chunk the policy returned (one of
those; tried apart only when it equals none of them). `MetaWorldSim.restore` is
exact, so the episode goes on as if the oracle had not looked. A chunk's trial stops where
the episode would: after `execute` actions, at its first success, or at `max_steps`.

Outcomes of one chunk (`Outcome`):
- primary: `success` (info["success"] at one of the executed steps) and `max_reward` (the
  maximum of Meta-World's dense shaped reward, 0 … 10, over the executed steps). Chunks
  rank by the pair (success, max_reward) lexicographically: a chunk that succeeds beats one
  that does not, and among equals the higher maximum reward wins. Equal pairs are ties
  (the simulator is deterministic, so equal means exactly equal). The scalar `value` =
  max_reward + 10 · success orders chunks the same way (rewards lie in [0, 10]) and is what
  differences (regret) are taken of, in reward units.
- long-run: `long_run` = the episode can still be finished: the chunk succeeded, or
  Meta-World's scripted expert, replanning every step from the state the chunk left,
  succeeds within the episode's remaining steps. From the start of an episode the expert
  succeeds on the benchmark's tasks (tests/sim/test_evaluate.py), so a chunk after which
  it fails has left a scene the task's own controller cannot repair in the time left (e.g.
  a puck pushed out of reach): harm the next few rewards need not show. It costs up to the
  remaining episode of physics steps per candidate.

Selection among the proposals: the oracle's choice is the best proposal by the primary
outcome, the lowest index among ties (so proposal 0, the plain sample, wins a full tie).
Regret of a chunk = value(oracle's choice) − value(chunk); it is negative when a LAR chunk
beats every proposal. A regret is **large** when it is at least `LARGE_REGRET` = 0.5 reward
units: 5 % of the reward scale; nearly every success the chunk misses while the best
proposal reaches it counts (the success adds 10 to the value). The rule is fixed here,
before any result: one outcome (the primary) defines both the regret and its label, so the
gate's AUROC is read against the same yardstick as the regret.

`vam-oracle` (`policies.OracleChoice`) executes the oracle's choice instead of its own:
the ceiling of any selection rule among the same N proposals.

`diagnostics(decisions)` summarises one variant (docs/inference.md, "The per-decision oracle").
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from tau0_jax.base.stats import auroc, spearman, top1_agreement
from tau0_jax.policy.api import Observation
from tau0_jax.sim.metaworld_env import MetaWorldSim, SimSnapshot, robot_to_env_action
from tau0_jax.sim.policies import ScriptedExpert

__all__ = ["LARGE_REGRET", "SUCCESS_VALUE", "DecisionOutcomes", "Oracle", "Outcome", "dense_ranks", "diagnostics"]

SUCCESS_VALUE = 10.0  # value = max_reward + SUCCESS_VALUE · success: Meta-World's rewards lie in [0, 10]
LARGE_REGRET = 0.5  # reward units: a regret at least this large is "large"


@dataclasses.dataclass(frozen=True)
class Outcome:
    """The true outcome of one candidate chunk (module docstring)."""

    success: bool  # info["success"] at one of the executed steps
    max_reward: float  # the maximum dense reward over the executed steps
    steps: int  # actions executed (execute, fewer at a success or at max_steps)
    long_run: bool  # the chunk succeeded, or the scripted expert finishes the episode after it
    long_run_steps: int  # the expert's steps after the chunk (0 when the chunk succeeded)

    @property
    def key(self) -> tuple[bool, float]:
        """What chunks are ranked by, lexicographically."""
        return self.success, self.max_reward

    @property
    def value(self) -> float:
        """max_reward + 10 · success: ordered as `key`, in reward units."""
        return self.max_reward + SUCCESS_VALUE * self.success


def dense_ranks(outcomes: Sequence[Outcome]) -> np.ndarray:
    """0, 1, 2, … by `Outcome.key`, the worst 0; tied outcomes share a rank."""
    levels = sorted({o.key for o in outcomes})
    return np.array([levels.index(o.key) for o in outcomes], np.float64)


@dataclasses.dataclass
class DecisionOutcomes:
    """One decision under the oracle: every candidate tried and what the policy chose."""

    task: str
    seed: int  # the episode's layout seed
    t: int  # the decision's control step
    labels: list[str]  # per outcome: "proposal i", "lar", the extras' labels, "chosen" (only when it is none)
    outcomes: list[Outcome]
    num_proposals: int  # N: outcomes[:N] are the proposals
    chosen: int  # index into outcomes: the chunk the policy returned
    executed: int  # index into outcomes: the chunk that ran (vam-oracle: the oracle's choice)
    rcs_pick: int | None  # the RCS pick (the record's "best", ttc.rcs_pick) before LAR (None without RCS scores)
    lar: int | None  # index into outcomes of the LAR chunk (None when LAR did not run)
    branch: str | None  # the policy's record["branch"]
    scores: list[float] | None  # S_RCS per proposal
    J: list[float] | None  # ACVS J per proposal (when ACVS ran)
    proposal_actions: np.ndarray  # [N, k, 4] the proposals' Meta-World actions over the executed k steps

    @property
    def proposals(self) -> list[Outcome]:
        return self.outcomes[: self.num_proposals]

    @property
    def proposal_ranks(self) -> np.ndarray:
        return dense_ranks(self.proposals)

    @property
    def distinct(self) -> bool:
        """The proposals' outcomes are not all equal (rank statistics mean something)."""
        return len({o.key for o in self.proposals}) > 1

    @property
    def best(self) -> int:
        """The oracle's choice: the best proposal, the lowest index among ties."""
        return int(np.argmax(self.proposal_ranks))

    def regret(self, index: int) -> float:
        """value(the oracle's choice) − value(outcomes[index]), in reward units."""
        return self.proposals[self.best].value - self.outcomes[index].value

    def to_json(self) -> dict[str, Any]:
        """Everything but the proposals' actions; each outcome with its value."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "proposal_actions"}
        d["outcomes"] = [dataclasses.asdict(o) | {"value": o.value} for o in self.outcomes]
        d["best"] = self.best
        return d


class Oracle:
    """The `oracle` callback of `rollout.run_episode` (module docstring). `choose`: execute the
    oracle's choice among the proposals instead of the policy's chunk (`vam-oracle`)."""

    def __init__(self, *, choose: bool = False):
        self.choose = choose
        self._expert = ScriptedExpert(horizon=1)

    def __call__(self, sim: MetaWorldSim, entry: dict[str, Any], actions: np.ndarray, execute: int) -> np.ndarray:
        record = entry["record"]
        if record.get("candidate_actions") is None:
            if self.choose:
                raise ValueError(
                    "the oracle executes the best of record['candidate_actions'] (vam-oracle), and this policy's "
                    f"record has no such key (keys: {sorted(record)})"
                )
            return actions  # a policy without candidates (the baselines): nothing to compare
        chunks = [np.asarray(c, np.float32) for c in record["candidate_actions"]]
        n = len(chunks)
        labels = [f"proposal {i}" for i in range(n)]
        lar = None
        if record.get("lar_actions") is not None:
            lar = len(chunks)
            chunks.append(np.asarray(record["lar_actions"], np.float32))
            labels.append("lar")
        for label, chunk in (record.get("extra_actions") or {}).items():
            if label in labels or label == "chosen":
                raise ValueError(f"record['extra_actions'] label {label!r} clashes with the oracle's own labels")
            chunks.append(np.asarray(chunk, np.float32))
            labels.append(label)
        chosen = next((i for i, c in enumerate(chunks) if np.array_equal(c, actions)), None)
        if chosen is None:
            chosen = len(chunks)
            chunks.append(np.asarray(actions, np.float32))
            labels.append("chosen")
        snap = sim.snapshot()
        outcomes = [self._outcome(sim, snap, c[:execute]) for c in chunks]
        scores, values = record.get("scores"), record.get("J")
        decision = DecisionOutcomes(
            task=sim.task,
            seed=snap.seed,
            t=int(entry["t"]),
            labels=labels,
            outcomes=outcomes,
            num_proposals=n,
            chosen=chosen,
            executed=chosen,
            rcs_pick=None if scores is None else int(record["best"]),
            lar=lar,
            branch=record.get("branch"),
            scores=None if scores is None else [float(s) for s in scores],
            J=None if values is None else [float(j) for j in values],
            proposal_actions=robot_to_env_action(np.stack(chunks[:n])[:, :execute]),
        )
        if self.choose:
            decision.executed = decision.best
        entry["oracle"] = decision
        return chunks[decision.executed]

    def _outcome(self, sim: MetaWorldSim, snap: SimSnapshot, actions: np.ndarray) -> Outcome:
        """Run `actions` from `snap` as the episode would, then the long-run measure; restore."""
        try:
            rewards, success = [], False
            for a in actions:
                if sim.done:
                    break
                step = sim.step(a)
                rewards.append(step.reward)
                if step.success:
                    success = True
                    break
            if not rewards:
                raise RuntimeError(f"{sim.task}: an oracle trial at step {snap.last.t} of {sim.max_steps} ran no step")
            long_run, long_steps = (True, 0) if success else self._expert_finishes(sim)
            return Outcome(success, float(max(rewards)), len(rewards), long_run, long_steps)
        finally:
            sim.restore(snap)

    def _expert_finishes(self, sim: MetaWorldSim) -> tuple[bool, int]:
        """(the scripted expert, replanning every step, succeeds before max_steps; its steps)."""
        expert = self._expert
        if expert.sim is not sim:
            expert.attach(sim)
        expert.reset(sim.instruction)
        steps = 0
        while not sim.done:
            last = sim.last
            assert last is not None  # the oracle runs inside an episode
            action = expert.infer(Observation(images={}, state=last.state, timestamp=last.t / sim.control_hz))
            steps += 1
            if sim.step(action.actions[0]).success:
                return True, steps
        return False, steps


# ----------------------------------------------------------------------------------------
# Diagnostics of one variant
# ----------------------------------------------------------------------------------------


def _mean(xs) -> float | None:
    """The mean of the finite values, None without any."""
    v = [float(x) for x in xs if x is not None and math.isfinite(x)]
    return float(np.mean(v)) if v else None


def _share(flags) -> float | None:
    flags = list(flags)
    return float(np.mean(flags)) if flags else None


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _rank_statistics(decisions: Sequence[DecisionOutcomes], field: str) -> dict[str, Any] | None:
    """Spearman ρ and top-1 agreement of a per-proposal score (`scores` or `J`) against the
    true outcome, over the decisions whose proposals' outcomes differ and that have it."""
    ds = [d for d in decisions if d.distinct and getattr(d, field) is not None]
    if not ds:
        return None
    rhos = [spearman(getattr(d, field), d.proposal_ranks) for d in ds]
    tops = [top1_agreement(getattr(d, field), d.proposal_ranks) for d in ds]
    return {
        "decisions": len(ds),
        "spearman": _mean(rhos),
        "spearman_decisions": sum(math.isfinite(r) for r in rhos),  # ρ is undefined where the scores tie
        "top1": _mean(t.agreement for t in tops),
        "top1_chance": _mean(t.chance for t in tops),
        "uniform": _mean(1.0 / d.num_proposals for d in ds),
    }


def _pairwise_rms(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """RMS difference of every row of a [n, d] with every row of b [m, d] -> [n, m]."""
    sq = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
    return np.sqrt(np.clip(sq, 0.0, None) / a.shape[1])


def _diversity(decisions: Sequence[DecisionOutcomes]) -> dict[str, float | None]:
    """Mean pairwise RMS between one decision's proposals (Meta-World action units, the
    executed steps) against the mean RMS between proposals of different decisions of the same
    task."""
    within = []
    for d in decisions:
        x = d.proposal_actions.reshape(d.num_proposals, -1).astype(np.float64)
        if len(x) > 1:
            within.append(_pairwise_rms(x, x)[np.triu_indices(len(x), 1)].mean())
    total, pairs = 0.0, 0
    for task in sorted({d.task for d in decisions}):
        ds = [d for d in decisions if d.task == task]
        if len({x.proposal_actions.shape[1:] for x in ds}) != 1:
            continue  # chunks of several lengths (another execute) are not compared
        x = np.concatenate([d.proposal_actions.reshape(d.num_proposals, -1) for d in ds]).astype(np.float64)
        owner = np.repeat(np.arange(len(ds)), [d.num_proposals for d in ds])
        other = owner[:, None] != owner[None, :]
        total += float(_pairwise_rms(x, x)[other].sum())
        pairs += int(other.sum())
    w = _mean(within)
    across = total / pairs if pairs else None
    return {"within_rms": w, "across_rms": across, "ratio": None if w is None or not across else w / across}


def _margin(scores: Sequence[float]) -> float:
    """The best score minus the mean of the others (tau0_jax.inference.ttc.gate_value "margin")."""
    s = np.asarray(scores, np.float64)
    return float(s.max() - (s.sum() - s.max()) / (len(s) - 1))


def diagnostics(decisions: Sequence[DecisionOutcomes]) -> dict[str, Any] | None:
    """One variant's oracle diagnostics over its decisions (docs/inference.md, "The per-decision
    oracle"); None without decisions. Rank statistics count only the decisions whose
    proposals' outcomes differ; regret and the gate count every decision."""
    if not decisions:
        return None
    regrets = [d.regret(d.chosen) for d in decisions]
    # (decision, its RCS pick, its S_RCS) and (decision, its LAR chunk's outcome)
    scored = [(d, d.rcs_pick, d.scores) for d in decisions if d.rcs_pick is not None and d.scores]
    with_lar = [(d, d.outcomes[d.lar]) for d in decisions if d.lar is not None]
    gate = None
    if scored:
        large = [d.regret(pick) >= LARGE_REGRET for d, pick, _ in scored]
        gate = {
            "decisions": len(scored),
            "large": int(sum(large)),
            # a low best S_RCS should flag a large regret of the RCS pick: the AUROC of −max S_RCS
            "auroc": _finite(auroc([-max(s) for _, _, s in scored], large)),
            # the margin gate (ttc.gate_value "margin"): best S_RCS minus the others' mean
            "auroc_margin": _finite(auroc([-_margin(s) for _, _, s in scored], large))
            if all(len(s) > 1 for _, _, s in scored)
            else None,
            "lar_rate": _share(d.branch in ("lar", "acvs-select") for d in decisions),  # below γ
        }
    lar = None
    if with_lar:
        lar = {
            "decisions": len(with_lar),
            "minus_best": _mean(o.value - d.proposals[d.best].value for d, o in with_lar),
            "minus_mean": _mean(o.value - float(np.mean([p.value for p in d.proposals])) for d, o in with_lar),
            "at_least_best": _share(o.key >= d.proposals[d.best].key for d, o in with_lar),
        }
    return {
        "decisions": len(decisions),
        "proposals": max(d.num_proposals for d in decisions),
        "distinct": {"decisions": sum(d.distinct for d in decisions), "share": _share(d.distinct for d in decisions)},
        "rcs": _rank_statistics(decisions, "scores"),
        "acvs": _rank_statistics(decisions, "J"),
        "regret": {
            "mean": _mean(regrets),
            "max": float(max(regrets)),
            "large": int(sum(r >= LARGE_REGRET for r in regrets)),
            "large_share": _share(r >= LARGE_REGRET for r in regrets),
            "threshold": LARGE_REGRET,
        },
        "long_run": {
            "chosen": _share(d.outcomes[d.chosen].long_run for d in decisions),
            "best": _share(d.proposals[d.best].long_run for d in decisions),
            "any_proposal": _share(any(o.long_run for o in d.proposals) for d in decisions),
            "chosen_fails_best_succeeds": _share(
                d.proposals[d.best].long_run and not d.outcomes[d.chosen].long_run for d in decisions
            ),
        },
        "lar": lar,
        "gate": gate,
        "diversity": _diversity(decisions),
    }
