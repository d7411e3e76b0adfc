"""Red flags: the DQN debugging checklist ("Common Bugs and Debugging" and "Red Flags Checklist"
of the guide "Master DQN, Double DQN, Dueling DQN, Rainbow - value-based methods for discrete
actions", ``docs/debugging.md``) as checks a run makes on itself, and ``jaxdqn doctor``'s report.

Two kinds of check, each a warning and never an error (a study may want a flagged setting):

- **Settings** (``settings_flags``), before any compute: a single frame of pixels, no target
  network, a small replay, a large learning rate, exploration that never decays or decays too
  fast, a batch outside 16..256.
- **Live** (``Monitor``), from the rows the loop already writes (training metrics every
  ``log_every`` steps, episode ends, evaluations) and statistics of the stored rewards taken
  when the loop writes them to the replay, so they cost no device call: rewards above 100,
  returns outside a distributional head's support, divergence, overestimation, Q-values
  collapsed to a constant or to zero, the loss rising, an early best followed by a collapse.

Each flag fires at most once per member with the step, the evidence and the fix, as a row
``{"step", "seed", "red_flag", "evidence", "fix"}`` (``setting`` too in a sweep). The catalogue
``CHECKLIST`` is in the checklist's order, which ``jaxdqn doctor`` keeps. The thresholds are the
constants below; ``docs/debugging.md`` says why each is where it is.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque

import numpy as np

from jaxdqn.agent.learners import elementwise_loss
from jaxdqn.config import SCHEDULED_VALUES, NetworkConfig, TrainConfig, with_hyper


@dataclasses.dataclass(frozen=True)
class Flag:
    """One entry of the checklist: its name, what it is, why it matters and what to try."""

    name: str
    what: str
    why: str
    fix: str


CHECKLIST: tuple[Flag, ...] = (
    Flag(
        "single-frame",
        "pixel observations with a single frame",
        "one frame shows positions but no velocities, so the state is not Markov",
        "stack 4 frames (Atari ids do; wrap other pixel envs in gymnasium.wrappers.FrameStackObservation)",
    ),
    Flag(
        "no-target-network",
        "no target network (or one synced after every update at tau 1)",
        "the bootstrap target moves with every update, which invites divergence",
        "drop --agent.no-target-network, or sync every 1000-5000 env steps' worth of updates "
        "(--agent.target-update-period), or use Polyak averaging (--agent.tau 0.005)",
    ),
    Flag(
        "small-replay",
        "a small replay buffer",
        "a small buffer replays recent, correlated transitions: poor sample efficiency",
        "raise --replay.capacity (100k is typical, 1M on Atari)",
    ),
    Flag(
        "high-learning-rate",
        "a learning rate above 1e-3",
        "large steps on a moving target make training unstable",
        "lower --optim.learning-rate (1e-4 to 5e-4 is the usual range)",
    ),
    Flag(
        "no-exploration-decay",
        "exploration that never decays",
        "the agent explores as much at the end as at the start, and never exploits what it learned",
        "anneal it: set the start above the end (--explore.start-e 1 --explore.end-e 0.05)",
    ),
    Flag(
        "fast-exploration-decay",
        "exploration that decays over less than 5% of the run",
        "the agent exploits before it has learned anything worth exploiting",
        "decay over about 10% of the run (--explore.exploration-fraction 0.1)",
    ),
    Flag(
        "batch-size",
        "a batch size outside 16..256",
        "too small gives noisy gradients, too large slow and stale updates",
        "use 32-128 (--replay.batch-size)",
    ),
    Flag(
        "large-rewards",
        "rewards above 100 in magnitude (root mean square)",
        "the TD errors and gradients scale with the rewards, and so does the step a learning rate takes",
        "scale them (--env.reward-scale 0.01) or normalise them (--env.normalize-reward); clip "
        "(--env.reward-clip 1) only where rewards are naturally -1/0/+1",
    ),
    Flag(
        "narrow-support",
        "returns outside the distributional support [v_min, v_max]",
        "C51 projects a return beyond the support onto its edge atom, so the values are clipped there and "
        "the actions whose returns lie beyond it look alike",
        "set --network.v-min and --network.v-max to cover the discounted returns (up to max |r| / (1 - gamma)), "
        "or scale the rewards (--env.reward-scale)",
    ),
    Flag(
        "wide-support",
        "a distributional support far wider than the returns",
        "the returns lie within half a gap between the support's atoms of zero, so most of every value's "
        "probability sits on the atom nearest zero and the actions' distributions can hardly differ",
        "narrow --network.v-min and --network.v-max to the discounted returns the agent reaches (C51's [-10, 10] "
        "for rewards of 0 or 1 per step), or add atoms (--network.num-atoms)",
    ),
    Flag(
        "divergence",
        "Q-values beyond what any policy can earn",
        "|Q| above max |r| / (1 - gamma) cannot be a value of these rewards: the updates diverge",
        "1. keep a target network, 2. lower the learning rate, 3. scale the rewards, 4. enlarge the replay",
    ),
    Flag(
        "collapse",
        "an early best evaluation followed by a collapse",
        "the policy was learned and then lost (overfitting, or values drifting away)",
        "lower the learning rate, slow the target (--agent.target-update-period up, --agent.tau down), "
        "enlarge the replay, or keep the best checkpoint",
    ),
    Flag(
        "overestimation",
        "Q-values far above the returns the agent gets",
        "the max over noisy estimates biases Q upward, and the bias compounds through bootstrapping",
        "1. Double DQN (--agent.double), 2. a lower learning rate, 3. a slower target, 4. check the reward function",
    ),
    Flag(
        "q-collapsed",
        "Q-values collapsed to a constant or stuck near zero",
        "the network is not learning: dead units, or steps too small to move it",
        "check the learning rate (too low, or so high it killed the units) and that rewards reach the replay",
    ),
    Flag(
        "loss-rising",
        "the training loss rising by orders of magnitude",
        "a loss that grows along training means the updates overshoot",
        "lower the learning rate; clip gradients (--optim.max-grad-norm 10); use the Huber loss (--agent.loss huber)",
    ),
)
FLAGS = {flag.name: flag for flag in CHECKLIST}

MIN_REPLAY = 10_000  # rows per seed; the guide: "< 10k: poor efficiency"
MIN_REPLAY_PIXELS = 100_000  # the guide: "below 100k for Atari"
MAX_LEARNING_RATE = 1e-3
BATCH_SIZES = (16, 256)
MIN_DECAY_FRACTION = 0.05  # the guide: decaying over less than 5% of the steps is too fast ...
MIN_DECAY_STEPS = 100_000  # ... unless the decay is long anyway (the papers: 100k MinAtar steps, 1M Atari frames)
MAX_REWARD = 100.0  # of the rewards' root mean square: LunarLander's rare +-100 ends keep it near 10
OVERESTIMATION_RATIO = 10.0  # the guide's example is a 20x gap; healthy runs stay below 2x
RECENT_EPISODES = 20  # the returns Q is compared with
GROWTH_LOGS = 3  # consecutive logs of doubling that make Q outside its bound a divergence
OVERESTIMATION_LOGS = 2  # consecutive logs the gap must hold for
FLAT_LOGS = 5  # consecutive logs Q must stay flat for
FLAT_FRACTION = 0.05  # "near zero": below 5% of the returns' size
LOSS_WINDOW = 10  # logs
LOSS_GROWTH = 100.0  # two orders of magnitude ...
LOSS_LEVEL = 0.1  # ... to above the loss of a TD error of a tenth of the values' range
COLLAPSE_KEPT = 0.25  # the latest evaluations kept less than a quarter of the best's gain
COLLAPSE_NOISE = 2.0  # ... and fell by more than this many standard errors of the two means' difference
WIDE_SUPPORT_GAPS = 0.5  # the returns must reach this many gaps between atoms from zero ...
WIDE_SUPPORT_FROM = 0.5  # ... judged from half the run on, once the agent has learned what it will


def flag_row(name: str, step: int, evidence: str, **labels) -> dict:
    """A red-flag row: ``labels`` are ``seed`` (and ``setting``) where the flag is a member's."""
    return {"step": step, **labels, "red_flag": name, "evidence": evidence, "fix": FLAGS[name].fix}


def describe(row: dict) -> str:
    """One line for the terminal: the flag, whose it is, the evidence and the fix."""
    who = [f"{key} {row[key]}" for key in ("setting", "seed") if key in row]
    where = ", ".join([*who, f"step {row['step']}"])
    return f"red flag {row['red_flag']} ({where}): {row['evidence']}; try: {row['fix']}"


def is_pixels(obs_shape: tuple[int, ...], obs_dtype) -> bool:
    """uint8 images ``[H, W]`` or ``[H, W, C]`` of at most 4 channels and sides >= 36 (the size
    from which the Nature torso applies)."""
    if np.dtype(obs_dtype) != np.uint8 or len(obs_shape) not in (2, 3):
        return False
    return min(obs_shape[:2]) >= 36 and (len(obs_shape) == 2 or obs_shape[2] <= 4)


def settings_flags(cfg: TrainConfig, obs_shape: tuple[int, ...], obs_dtype, frame_stack: int, **labels) -> list[dict]:
    """The settings red flags of ``cfg`` for observations of ``obs_shape``/``obs_dtype`` that
    stack ``frame_stack`` frames, as rows at step 0 (``labels``: ``setting`` in a sweep)."""
    rows = []

    def flag(name: str, evidence: str) -> None:
        rows.append(flag_row(name, 0, evidence, **labels))

    pixels = is_pixels(obs_shape, obs_dtype)
    if pixels and frame_stack == 1 and (len(obs_shape) == 2 or obs_shape[-1] in (1, 3)):
        flag("single-frame", f"observations {tuple(obs_shape)} uint8 are one frame (frame_stack=1)")
    agent = cfg.agent
    if not agent.target_network:
        flag("no-target-network", "target_network=False: the bootstrap is the online network")
    elif agent.target_update_period == 1 and agent.tau == 1.0:
        flag("no-target-network", "target_update_period=1 with tau=1.0 copies the online network after every update")
    rows_per_seed = cfg.replay.capacity * cfg.num_envs
    minimum = MIN_REPLAY_PIXELS if pixels else MIN_REPLAY
    if cfg.replay.mode == "latest":
        flag("small-replay", f"replay.mode='latest' trains on the newest {cfg.replay.batch_size} transitions only")
    elif rows_per_seed < minimum:
        kind = "pixel observations" if pixels else "this env"
        flag("small-replay", f"capacity {rows_per_seed:,} rows per seed is below {minimum:,} (for {kind})")
    if cfg.optim.learning_rate > MAX_LEARNING_RATE:
        rate = cfg.optim.learning_rate
        flag("high-learning-rate", f"{cfg.optim.name} learning_rate={rate:g} is above {MAX_LEARNING_RATE:g}")
    flag_exploration(cfg, flag)
    low, high = BATCH_SIZES
    if not low <= cfg.replay.batch_size <= high:
        flag("batch-size", f"batch_size={cfg.replay.batch_size} is outside {low}..{high}")
    return rows


def run_settings_flags(cfg: TrainConfig, settings: list[dict] | None, *observed) -> list[dict]:
    """``settings_flags`` of a run, or of each setting of a sweep (``settings``: its
    ``SWEEPABLE`` values), labelled with its index; ``observed``: shape, dtype, frame stack."""
    if settings is None:
        return settings_flags(cfg, *observed)
    return [
        row
        for k, values in enumerate(settings)
        for row in settings_flags(with_hyper(cfg, values), *observed, setting=k)
    ]


def flag_exploration(cfg: TrainConfig, flag) -> None:
    """The two exploration flags: a scheduled value that never changes (noisy nets explore by
    their noise, so their epsilon of 0 is no flag), or one that decays within less than
    ``MIN_DECAY_FRACTION`` of the run and fewer than ``MIN_DECAY_STEPS`` steps."""
    explore = cfg.explore.resolved(cfg.network.noisy)
    fields = SCHEDULED_VALUES.get(explore.policy)
    if fields is None or cfg.network.noisy:
        return
    start, end = (getattr(explore, name) for name in fields)
    if start == end:
        flag("no-exploration-decay", f"{fields[0]}={start:g} equals {fields[1]}={end:g}")
        return
    decay = explore.exploration_fraction * cfg.schedule_horizon
    if decay < MIN_DECAY_FRACTION * cfg.total_steps and decay < MIN_DECAY_STEPS:
        flag(
            "fast-exploration-decay",
            f"it decays over {decay:,.0f} of {cfg.total_steps:,} steps ({decay / cfg.total_steps:.1%})",
        )


def one_error_loss(cfg: TrainConfig, error: float) -> float:
    """The configured TD loss of one error of size ``error`` (``learners.elementwise_loss``; an
    eager call, made once per log and seed, not per step)."""
    return float(elementwise_loss(cfg.agent.loss, error, cfg.agent.huber_delta))


def mean_return_to_go(episode_return: float, length: int, gamma: float) -> float:
    """The mean over an episode's steps of the discounted return from each step on, for its
    return spread evenly over its ``length`` steps: ``r/(1-g) * (1 - g (1-g^T)/(T(1-g)))``, with
    ``r = return/T`` (exact for a constant reward per step, within about 2x for one reward at an
    end); the limit ``r (T+1)/2`` at ``gamma = 1``. The episode rows hold the return and the
    length, so this costs nothing per env step."""
    if length <= 0:
        return 0.0
    per_step = episode_return / length
    if gamma >= 1.0:
        return per_step * (length + 1) / 2
    return per_step / (1 - gamma) * (1 - gamma * (1 - gamma**length) / (length * (1 - gamma)))


@dataclasses.dataclass
class MemberHistory:
    """What the live checks remember of one member: recent rows' values and the flags fired."""

    returns_to_go: deque = dataclasses.field(default_factory=lambda: deque(maxlen=RECENT_EPISODES))
    first_returns: list = dataclasses.field(default_factory=list)  # the env returns of the first 10 episodes
    largest_return_to_go: float = 0.0  # the largest size of the recent returns-to-go's mean so far
    q: deque = dataclasses.field(default_factory=lambda: deque(maxlen=max(GROWTH_LOGS, FLAT_LOGS) + 1))
    q_state_std: deque = dataclasses.field(default_factory=lambda: deque(maxlen=FLAT_LOGS))
    losses: deque = dataclasses.field(default_factory=lambda: deque(maxlen=LOSS_WINDOW))
    evals: list = dataclasses.field(default_factory=list)
    eval_errors: list = dataclasses.field(default_factory=list)  # each evaluation mean's standard error
    fired: set = dataclasses.field(default_factory=set)

    def recent_return_to_go(self) -> float | None:
        return float(np.mean(self.returns_to_go)) if len(self.returns_to_go) >= 5 else None


class Monitor:
    """The live checks over a run's rows (``observe``), for members labelled ``labels[m]``
    (``(setting or None, seed)``, as the rows carry them) with discount ``gammas[m]``.

    The checks read only the rows and the statistics of the stored rewards, so a resumed run
    rebuilds its monitor from the rows it had written (``replay``) and flags as the unbroken run.
    """

    def __init__(self, cfg: TrainConfig, labels: list[tuple[int | None, int]], gammas):
        self.cfg = cfg
        self.index = {label: m for m, label in enumerate(labels)}
        self.gammas = np.asarray(gammas, np.float64)
        self.members = [MemberHistory() for _ in labels]
        self.check_loss = not cfg.network.distributional  # a cross-entropy is bounded: no loss flag

    def replay(self, rows: list[dict]) -> list[dict]:
        """Take in rows written earlier (a resumed run's), checking nothing; return the
        red-flag rows among them."""
        self.observe(rows, None)
        return [row for row in rows if "red_flag" in row]

    def observe(self, rows: list[dict], reward_stats: np.ndarray | None) -> list[dict]:
        """Take in ``rows`` in order and return the red-flag rows they raise; ``reward_stats
        [M, 4]``: each member's smallest and largest stored reward so far, the sum of their
        squares and their count (``jaxdqn.host.rewards.RewardStats``; ``None``: check
        nothing)."""
        flags = []
        for row in rows:
            m = self.index.get((row.get("setting"), row["seed"]))
            if m is None:
                continue
            member = self.members[m]
            if "red_flag" in row:
                member.fired.add(row["red_flag"])
                continue
            found: list[tuple[str, str]] = []
            if "episodic_return" in row:
                self.take_episode(member, row, self.gammas[m])
            if "eval_return" in row:
                member.evals.append(row["eval_return"])
                member.eval_errors.append(row.get("eval_return_std", 0.0) / math.sqrt(self.cfg.loop.eval_episodes))
                if reward_stats is not None:
                    found += self.check_evals(member)
            if "loss" in row:
                member.losses.append(row["loss"])
                if "q_mean" in row and "q_max" in row:
                    member.q.append((row["q_max"], row["q_mean"]))
                    member.q_state_std.append(row.get("q_state_std", math.nan))
                if reward_stats is not None and reward_stats[m, 3] > 0:
                    found += self.check_values(member, reward_stats[m], m, row["step"])
            labels = {key: row[key] for key in ("setting", "seed") if key in row}
            for name, evidence in found:
                if name not in member.fired:
                    member.fired.add(name)
                    flags.append(flag_row(name, row["step"], evidence, **labels))
        return flags

    @staticmethod
    def take_episode(member: MemberHistory, row: dict, gamma: float) -> None:
        stored = row.get("stored_return", row["episodic_return"] + row.get("intrinsic_return", 0.0))
        member.returns_to_go.append(mean_return_to_go(stored, row["episodic_length"], gamma))
        g = member.recent_return_to_go()
        if g is not None:
            member.largest_return_to_go = max(member.largest_return_to_go, abs(g))
        if len(member.first_returns) < 10:
            member.first_returns.append(row["episodic_return"])

    def check_values(self, member: MemberHistory, stats: np.ndarray, m: int, step: int) -> list[tuple[str, str]]:
        """The flags of a metric row at ``step``: rewards, the support, divergence,
        overestimation, flat Q, rising loss (``stats``: the member's row of ``observe``'s
        ``reward_stats``)."""
        found = []
        r_min, r_max, rms = float(stats[0]), float(stats[1]), math.sqrt(stats[2] / stats[3])
        if rms > MAX_REWARD:
            evidence = f"the stored rewards' root mean square is {rms:.4g} (range [{r_min:.4g}, {r_max:.4g}])"
            found.append(("large-rewards", evidence))
        gamma = self.gammas[m]
        if member.q and gamma < 1.0:
            found += check_divergence(member, r_min, r_max, gamma)
        g = member.recent_return_to_go()
        if g is not None and self.cfg.network.distributional:
            found += check_support(member, g, self.cfg.network.v_min, self.cfg.network.v_max)
            if step >= WIDE_SUPPORT_FROM * self.cfg.total_steps:
                found += check_wide_support(member, self.cfg.network)
        if g is not None and member.q:
            found += check_overestimation(member, g, r_min, r_max, gamma)
            found += check_flat(member, g)
        if self.check_loss and len(member.losses) == LOSS_WINDOW and gamma < 1.0:
            low, high = value_bounds(r_min, r_max, gamma)
            found += check_loss(member, one_error_loss(self.cfg, LOSS_LEVEL * (high - low)))
        return found

    @staticmethod
    def check_evals(member: MemberHistory) -> list[tuple[str, str]]:
        """``collapse``: the best evaluation came before the latest two, which both kept less than
        ``COLLAPSE_KEPT`` of its gain over the first episodes' returns (a gain of at least half
        their size), and each fell from it by more than ``COLLAPSE_NOISE`` standard errors of
        the difference of the two means (``std / sqrt(episodes)`` each): a fall of 10 episodes'
        mean from 0.9 to 0.5 can be noise, not a lost policy."""
        evals, errors = member.evals, member.eval_errors
        if len(evals) < 3 or not member.first_returns:
            return []
        baseline, best_at = float(np.mean(member.first_returns)), int(np.argmax(evals[:-2]))
        best = evals[best_at]
        gain = best - baseline
        if gain <= 0.5 * abs(baseline) or gain <= 0:
            return []
        kept = baseline + COLLAPSE_KEPT * gain
        beyond_noise = all(best - evals[i] > COLLAPSE_NOISE * math.hypot(errors[best_at], errors[i]) for i in (-2, -1))
        if max(evals[-2:]) <= kept and best >= max(evals) and beyond_noise:
            return [
                (
                    "collapse",
                    f"the best evaluation {best:g} fell to {evals[-2]:g} and then {evals[-1]:g} "
                    f"(the first episodes returned {baseline:g})",
                )
            ]
        return []


def value_bounds(r_min: float, r_max: float, gamma: float) -> tuple[float, float]:
    """``[min(0, r_min), max(0, r_max)] / (1 - gamma)``: every policy's discounted value lies
    there when every reward lies in ``[r_min, r_max]`` (``gamma < 1``)."""
    return min(0.0, r_min) / (1 - gamma), max(0.0, r_max) / (1 - gamma)


def check_support(member: MemberHistory, g: float, v_min: float, v_max: float) -> list[tuple[str, str]]:
    """``narrow-support``: the mean discounted return-to-go ``g`` of the recent episodes (in the
    stored rewards' units, as the support is) outside ``[v_min, v_max]``: the returns of part of
    the states the agent visits then lie beyond the support, whatever the head has learned. A
    mean inside the support can hide single states beyond it, so the flag errs on the quiet side."""
    if v_min <= g <= v_max:
        return []
    episodes = len(member.returns_to_go)
    evidence = f"the discounted return-to-go of the last {episodes} episodes averaged {g:.4g}"
    return [("narrow-support", f"{evidence}, outside the support [{v_min:g}, {v_max:g}]")]


def check_wide_support(member: MemberHistory, network: NetworkConfig) -> list[tuple[str, str]]:
    """``wide-support``: the largest size the recent episodes' mean discounted return-to-go has
    reached (``MemberHistory.largest_return_to_go``) is below ``WIDE_SUPPORT_GAPS`` of the
    support's gaps ``(v_max - v_min) / (num_atoms - 1)``: the counterpart of ``narrow-support``.
    MinAtar's rewards of 0 or 1 per step on [-100, 100] are the case: their returns-to-go of
    about 0.3-3 fall between the atoms 0 and 4. Called from half the run on
    (``WIDE_SUPPORT_FROM``), as an agent's returns start small and rise as it learns; a run
    that has earned no reward yet is not judged."""
    gap = (network.v_max - network.v_min) / (network.num_atoms - 1)
    largest = member.largest_return_to_go
    if largest == 0.0 or largest >= WIDE_SUPPORT_GAPS * gap:
        return []
    evidence = (
        f"the discounted return-to-go of the recent episodes averaged at most {largest:.3g} in size: "
        f"{largest / gap:.2g} of the gap of {gap:.3g} between the {network.num_atoms} atoms of "
        f"[{network.v_min:g}, {network.v_max:g}]"
    )
    return [("wide-support", evidence)]


def check_divergence(member: MemberHistory, r_min: float, r_max: float, gamma: float) -> list[tuple[str, str]]:
    """Q outside ``[min(0, r_min), max(0, r_max)] / (1 - gamma)`` (every policy's value lies
    there) by more than that interval's width, or outside it and doubling at each of the last
    ``GROWTH_LOGS`` logs."""
    low, high = value_bounds(r_min, r_max, gamma)
    width = high - low
    if width <= 0:  # no reward yet: no bound
        return []
    q_max, q_mean = member.q[-1]
    bound = f"[{low:.4g}, {high:.4g}], the values of rewards in [{r_min:g}, {r_max:g}] at gamma {gamma:g}"
    if q_max > high + width or q_mean < low - width:
        value = q_max if q_max > high + width else q_mean
        return [("divergence", f"Q reached {value:.4g}, far outside {bound}")]
    recent = [q for q, _ in list(member.q)[-(GROWTH_LOGS + 1) :]]
    doubling = len(recent) == GROWTH_LOGS + 1 and all(abs(b) >= 2 * abs(a) > 0 for a, b in zip(recent[:-1], recent[1:]))
    if doubling and q_max > high:
        return [("divergence", f"max Q doubled at each of the last {GROWTH_LOGS} logs to {q_max:.4g}, outside {bound}")]
    return []


def check_overestimation(member: MemberHistory, g: float, r_min: float, r_max: float, gamma: float):
    """Mean Q of the sampled transitions above ``OVERESTIMATION_RATIO`` times the mean
    discounted return-to-go of the recent episodes, at each of the last ``OVERESTIMATION_LOGS``
    logs, by more than a tenth of the value range (so near-zero returns do not trip it), and
    still inside that range (outside it, the values diverge: ``check_divergence``)."""
    recent = [q_mean for _, q_mean in list(member.q)[-OVERESTIMATION_LOGS:]]
    low, high = value_bounds(r_min, r_max, gamma) if gamma < 1 else (-math.inf, math.inf)
    width = high - low
    if g <= 0 or len(recent) < OVERESTIMATION_LOGS:
        return []
    if not all(OVERESTIMATION_RATIO * g < q <= high and q - g > 0.1 * width for q in recent):
        return []
    q = recent[-1]
    episodes = len(member.returns_to_go)
    return [
        (
            "overestimation",
            f"mean Q {q:.4g} is {q / g:.0f}x the discounted return-to-go {g:.4g} of the last {episodes} episodes",
        )
    ]


def check_flat(member: MemberHistory, g: float) -> list[tuple[str, str]]:
    """For the last ``FLAT_LOGS`` logs, the same values for every sampled state (``q_state_std``
    at most 1e-6 of the values' size: the network ignores its input), or max and mean Q both
    below ``FLAT_FRACTION`` of the recent returns-to-go's size."""
    recent = list(member.q)[-FLAT_LOGS:]
    if len(recent) < FLAT_LOGS:
        return []
    spreads = list(member.q_state_std)
    if all(spread <= 1e-6 * (1 + abs(q_max)) for spread, (q_max, _) in zip(spreads, recent, strict=True)):
        q_max, q_mean = recent[-1]
        evidence = f"every sampled state had the same Q-values (max {q_max:.4g}, mean {q_mean:.4g})"
        evidence += f" for {FLAT_LOGS} logs"
        return [("q-collapsed", evidence)]
    if g == 0 or not all(max(abs(q_max), abs(q_mean)) < FLAT_FRACTION * abs(g) for q_max, q_mean in recent):
        return []
    q_max, q_mean = recent[-1]
    evidence = f"Q stayed near zero (max {q_max:.3g}, mean {q_mean:.3g}) for {FLAT_LOGS} logs"
    return [("q-collapsed", f"{evidence} while the episodes' discounted return-to-go was {g:.3g}")]


def check_loss(member: MemberHistory, level: float) -> list[tuple[str, str]]:
    """The median loss of the last 3 logs of a ``LOSS_WINDOW`` window ``LOSS_GROWTH`` times that
    of its first 3, and above ``level``, the loss of one TD error of ``LOSS_LEVEL`` of the
    values' range. A DQN loss grows a lot while the values grow from 0 to theirs, but the errors
    of a healthy run stay a small part of those values."""
    losses = list(member.losses)
    early, late = float(np.median(losses[:3])), float(np.median(losses[-3:]))
    if late > LOSS_GROWTH * early and late > level:
        evidence = f"the loss rose from {early:.3g} to {late:.3g} over {LOSS_WINDOW} logs (above {level:.3g})"
        return [("loss-rising", evidence)]
    return []
