"""Frozen, keyword-only configuration dataclasses for the pure core.

Every field is validated in ``__post_init__``: a bad value raises ``ValueError`` (or ``TypeError``
for a wrong type) naming the field, the value and what is allowed, before anything is built or
traced. Periods and schedules are counted in the unit named in each field's comment.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Annotated, Any, Literal

import tyro

ACTIVATIONS = ("relu", "tanh", "gelu", "silu", "elu")
TORSOS = ("auto", "mlp", "minatar", "nature")


def require(condition: bool, field: str, value, allowed: str) -> None:
    """Raise ``ValueError`` for ``field`` unless ``condition`` holds."""
    if not condition:
        raise ValueError(f"{field}={value!r} is invalid: {allowed}.")


def require_int(field: str, value, minimum: int) -> None:
    """Check ``value`` is an int (not a bool) and ``>= minimum``."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{field}={value!r} must be an int (got {type(value).__name__}).")
    require(value >= minimum, field, value, f"must be an integer >= {minimum}")


def require_finite(field: str, value, lo: float, hi: float, *, lo_open=False, hi_open=False) -> None:
    """Check ``value`` is a real number in the interval ``lo .. hi`` (closed unless *_open)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{field}={value!r} must be a number (got {type(value).__name__}).")
    ok = math.isfinite(value)
    ok = ok and (value > lo if lo_open else value >= lo) and (value < hi if hi_open else value <= hi)
    left, right = "(" if lo_open else "[", ")" if hi_open else "]"
    require(ok, field, value, f"must be a finite number in {left}{lo}, {hi}{right}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class NetworkConfig:
    """The Q-network: a torso and a head (scalar, dueling, distributional; noisy or not)."""

    hidden_sizes: tuple[int, ...] = (120, 84)
    """Widths of the torso's hidden layers (CleanRL's CartPole network is 120-84)."""
    activation: Literal["relu", "tanh", "gelu", "silu", "elu"] = "relu"
    """Nonlinearity after every hidden layer."""
    dueling: bool = False
    """Dueling head (Wang et al. 2016): Q = V + (A - mean_a A)."""
    torso: Literal["auto", "mlp", "minatar", "nature"] = "auto"
    """Observation embedding: ``mlp`` (``hidden_sizes``), ``minatar`` (the MinAtar paper's CNN),
    ``nature`` (the Nature DQN CNN); ``auto`` picks from the observation shape (vector: mlp,
    [H, W, C] of side >= 36: nature, smaller grids: minatar)."""
    distributional: bool = False
    """C51 (Bellemare et al. 2017): a categorical head of ``num_atoms`` logits per action over the
    support ``linspace(v_min, v_max, num_atoms)``, trained by categorical Q-learning; Q is its
    expectation."""
    num_atoms: int = 51
    """Atoms of the distributional head's support."""
    v_min: float = -10.0
    """The distributional head's smallest atom (returns below it are projected onto it)."""
    v_max: float = 10.0
    """The distributional head's largest atom."""
    noisy: bool = False
    """Noisy nets (Fortunato et al. 2018): every fully connected layer gets factorised Gaussian
    noise, drawn afresh for every acting step and every pass of an update; epsilon then defaults
    to 0 (``ExplorationConfig``) and evaluation uses the mean weights."""
    noisy_sigma0: float = 0.5
    """The noisy layers' initial noise scale: ``sigma = noisy_sigma0 / sqrt(fan_in)``."""

    def __post_init__(self):
        if not isinstance(self.hidden_sizes, (tuple, list)):
            raise TypeError(f"hidden_sizes={self.hidden_sizes!r} must be a tuple of ints.")
        object.__setattr__(self, "hidden_sizes", tuple(self.hidden_sizes))
        for width in self.hidden_sizes:
            require_int("hidden_sizes", width, 1)
        require(self.activation in ACTIVATIONS, "activation", self.activation, f"choose one of {ACTIVATIONS}")
        require(self.torso in TORSOS, "torso", self.torso, f"choose one of {TORSOS}")
        for name in ("distributional", "noisy"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"{name}={getattr(self, name)!r} must be a bool.")
        require_int("num_atoms", self.num_atoms, 2)
        require_finite("v_min", self.v_min, -math.inf, math.inf, lo_open=True, hi_open=True)
        require_finite("v_max", self.v_max, -math.inf, math.inf, lo_open=True, hi_open=True)
        require(self.v_max > self.v_min, "v_max", self.v_max, f"must be greater than v_min={self.v_min}")
        require_finite("noisy_sigma0", self.noisy_sigma0, 0.0, math.inf, hi_open=True)


@dataclasses.dataclass(frozen=True, kw_only=True)
class OptimizerConfig:
    """The optimiser. Adam by default; RMSProp defaults are the Nature-DQN ones."""

    name: Literal["adam", "rmsprop"] = "adam"
    """``adam`` or ``rmsprop`` (centred, epsilon inside the square root, as in Nature DQN)."""
    learning_rate: float = 2.5e-4
    """Step size."""
    adam_eps: float = 1e-8
    """Adam's epsilon."""
    rmsprop_decay: float = 0.95
    """RMSProp's (squared-)gradient momentum; Nature DQN: 0.95."""
    rmsprop_eps: float = 0.01 / 32**2
    """Added to the centred second moment inside the sqrt. Nature's "min squared gradient" 0.01 was
    for a loss summed over a batch of 32; with the mean loss used here it becomes 0.01 / 32**2."""
    max_grad_norm: float | None = None
    """Clip gradients to this global norm before the optimiser (None: no clipping)."""

    def __post_init__(self):
        require(self.name in ("adam", "rmsprop"), "optimizer", self.name, "choose 'adam' or 'rmsprop'")
        require_finite("learning_rate", self.learning_rate, 0.0, math.inf, lo_open=True, hi_open=True)
        require_finite("adam_eps", self.adam_eps, 0.0, math.inf, hi_open=True)
        require_finite("rmsprop_decay", self.rmsprop_decay, 0.0, 1.0, hi_open=True)
        require_finite("rmsprop_eps", self.rmsprop_eps, 0.0, math.inf, hi_open=True)
        if self.max_grad_norm is not None:
            require_finite("max_grad_norm", self.max_grad_norm, 0.0, math.inf, lo_open=True, hi_open=True)


@dataclasses.dataclass(frozen=True, kw_only=True)
class AgentConfig:
    """The learning rule. Counted in gradient updates (the agent never sees env steps)."""

    learner: str = "q_learning"
    """The learner, by its name in ``jaxdqn.agent.learners.LEARNERS`` (``q_learning``: DQN, and Double
    DQN with ``double``; a fork registers its own with ``register_learner``)."""
    double: bool = False
    """Double DQN (van Hasselt et al. 2016): the online net selects, the target net evaluates."""
    loss: Literal["huber", "l2"] = "l2"
    """TD loss: ``l2`` = 0.5 * td**2, ``huber`` = rlax's Huber with ``huber_delta``."""
    huber_delta: float = 1.0
    """Huber loss threshold."""
    target_update_period: int = 50
    """Gradient updates between target syncs."""
    tau: float = 1.0
    """At each sync: target <- tau * online + (1 - tau) * target (1.0 is a hard copy)."""
    target_network: bool = True
    """Bootstrap from a target network; without it (the ablation ``--agent.no-target-network``)
    the bootstrap comes from the online network as it is before each update, gradient stopped,
    and ``target_update_period`` and ``tau`` are unused."""

    def __post_init__(self):
        if not isinstance(self.target_network, bool):
            raise TypeError(f"target_network={self.target_network!r} must be a bool.")
        require(bool(self.learner) and isinstance(self.learner, str), "learner", self.learner, "name a learner")
        require(self.loss in ("huber", "l2"), "loss", self.loss, "choose 'huber' or 'l2'")
        require_finite("huber_delta", self.huber_delta, 0.0, math.inf, lo_open=True, hi_open=True)
        require_int("target_update_period", self.target_update_period, 1)
        require_finite("tau", self.tau, 0.0, 1.0, lo_open=True)


@dataclasses.dataclass(frozen=True, kw_only=True)
class ReplayConfig:
    """The replay buffer and the return it builds at sample time."""

    capacity: int = 10_000
    """Rows kept per env (the buffer of one seed holds ``capacity * num_envs`` rows)."""
    batch_size: int = 128
    """Transitions sampled per gradient update."""
    n_step: int = 1
    """Steps in the bootstrapped return assembled at sample time."""
    gamma: float = 0.99
    """Discount factor."""
    prioritized: bool = False
    """Prioritised replay (Schaul et al. 2016): sample row i w.p. p_i / sum p, with
    p_i = (|td_i| + priority_eps)**alpha, and weight its loss by (N P(i))**-beta / max."""
    alpha: float = 0.6
    """Priority exponent (0: uniform sampling)."""
    beta0: float = 0.4
    """Importance exponent at step 0, annealed linearly to 1 over the schedule horizon
    (``schedule_steps``, or ``total_steps`` when that is unset), then 1."""
    priority_eps: float = 1e-6
    """Added to |td| so that no valid row gets priority 0."""
    mode: str | None = None
    """How batches are drawn, by the sampler's name in ``jaxdqn.replay.samplers.SAMPLERS``: ``uniform``,
    ``prioritized``, ``latest`` (no experience replay: each update trains on the newest
    ``batch_size`` transitions), or one a fork registers with ``register_sampler``; ``None``:
    ``prioritized`` with ``prioritized``, else ``uniform``."""

    def __post_init__(self):
        if not isinstance(self.prioritized, bool):
            raise TypeError(f"prioritized={self.prioritized!r} must be a bool.")
        if self.mode is not None:  # whether it reads priorities is the sampler's (``make_replay`` checks)
            require(bool(self.mode) and isinstance(self.mode, str), "mode", self.mode, "name a sampler")
        require_finite("alpha", self.alpha, 0.0, math.inf, hi_open=True)
        require_finite("beta0", self.beta0, 0.0, 1.0)
        require_finite("priority_eps", self.priority_eps, 0.0, math.inf, lo_open=True, hi_open=True)
        require_int("capacity", self.capacity, 2)
        require_int("batch_size", self.batch_size, 1)
        require_int("n_step", self.n_step, 1)
        require_finite("gamma", self.gamma, 0.0, 1.0)  # n_step < capacity: ``make_replay`` checks it


@dataclasses.dataclass(frozen=True, kw_only=True)
class ExplorationConfig:
    """Exploration: the policy that acts during training, the annealing schedule of its scheduled
    value (epsilon, temperature or noise scale) over env steps, and a count-based bonus."""

    policy: str = "epsilon-greedy"
    """The actor, by its name in ``jaxdqn.actors.ACTORS``: ``epsilon-greedy``, ``boltzmann``
    (softmax over Q / temperature), ``value-noise`` (argmax of Q plus Gaussian noise), or one a
    fork registers with ``register_actor``."""
    start_e: float | None = None
    """Epsilon at step 0 (None: 1.0, or 0.0 with noisy nets, which explore through their noise)."""
    end_e: float | None = None
    """Epsilon after the decay (None: 0.05, or 0.0 with noisy nets)."""
    start_temperature: float = 1.0
    """Boltzmann temperature at step 0 (in units of Q; 0 is greedy)."""
    end_temperature: float = 0.01
    """Boltzmann temperature after the decay."""
    start_eta: float = 1.0
    """Value-noise scale (the std of the noise added to Q) at step 0."""
    end_eta: float = 0.01
    """Value-noise scale after the decay."""
    exploration_fraction: float = 0.5
    """Fraction of the schedule horizon (``schedule_steps``, or ``total_steps`` when that is unset)
    over which the policy's value decays from its start to its end."""
    schedule: Literal["linear", "exponential"] = "linear"
    """Shape of the decay; ``exponential`` needs a start and an end > 0."""
    count_beta: float = 0.0
    """Count-based bonus (Tang et al. 2017): ``count_beta / sqrt(n(phi(s')))`` is added to each
    stored reward, ``n`` the visits of the successor's SimHash code; 0: off."""
    count_bits: int = 64
    """Bits ``k`` of the SimHash code ``phi(s) = sign(A s)`` (``A`` a fixed ``k x D`` Gaussian
    matrix per seed), at most 64."""

    def __post_init__(self):
        require(bool(self.policy) and isinstance(self.policy, str), "policy", self.policy, "name an actor")
        for name in ("start_e", "end_e"):
            if getattr(self, name) is not None:
                require_finite(name, getattr(self, name), 0.0, 1.0)
        for name in ("start_temperature", "end_temperature", "start_eta", "end_eta"):
            require_finite(name, getattr(self, name), 0.0, math.inf, hi_open=True)
        require_finite("count_beta", self.count_beta, 0.0, math.inf, hi_open=True)
        require_int("count_bits", self.count_bits, 1)
        require(self.count_bits <= 64, "count_bits", self.count_bits, "must be at most 64 (one uint64 code)")
        require_schedule(self)

    def resolved(self, noisy: bool) -> ExplorationConfig:
        """This config with the unset epsilons at their defaults: 1.0 -> 0.05, or 0 for noisy nets."""
        start, end = (0.0, 0.0) if noisy else (1.0, 0.05)
        return dataclasses.replace(
            self,
            start_e=start if self.start_e is None else self.start_e,
            end_e=end if self.end_e is None else self.end_e,
        )


# the built-in policies -> the fields their schedule runs between
SCHEDULED_VALUES = {
    "epsilon-greedy": ("start_e", "end_e"),
    "boltzmann": ("start_temperature", "end_temperature"),
    "value-noise": ("start_eta", "end_eta"),
}


def require_schedule(cfg) -> None:
    """Check the annealing fields that ``ExplorationConfig`` and ``TabularConfig`` share: the
    fraction, the shape, and for an exponential shape a start and end > 0 of the value the
    config's policy schedules (``SCHEDULED_VALUES``; unset epsilons are checked once resolved)."""
    require_finite("exploration_fraction", cfg.exploration_fraction, 0.0, 1.0)
    require(cfg.schedule in ("linear", "exponential"), "schedule", cfg.schedule, "choose 'linear' or 'exponential'")
    fields = SCHEDULED_VALUES.get(cfg.policy, ())
    if cfg.schedule == "exponential":
        for name in fields:
            value = getattr(cfg, name)
            if value is not None:
                require(value > 0, name, value, f"an exponential schedule needs {' and '.join(fields)} > 0")


def json_object(text: str) -> dict:
    """``--env.kwargs``: a JSON object (``'{"size": 6}'``) as a dict; ``ValueError`` naming the
    flag otherwise."""
    example = "give a JSON object such as '{\"size\": 6}'"
    try:
        value = json.loads(text)
    except json.JSONDecodeError as error:
        raise ValueError(f"env.kwargs={text!r} is not JSON ({error}); {example}.") from None
    if not isinstance(value, dict):
        raise ValueError(f"env.kwargs={text!r} is a JSON {type(value).__name__}, not an object; {example}.")
    return value


# the command line reads --env.kwargs as one JSON string (tyro would ask for key-value pairs)
JSON_OBJECT_FLAG = tyro.constructors.PrimitiveConstructorSpec(
    nargs=1,
    metavar="JSON",
    instance_from_str=lambda args: json_object(args[0]),
    is_instance=lambda value: isinstance(value, dict),
    str_from_instance=lambda value: [json.dumps(value)],
)


@dataclasses.dataclass(frozen=True, kw_only=True)
class EnvConfig:
    """How each env is made, and what the replay stores of its rewards.

    Every env, training and evaluation alike, is ``gymnasium.make(env_id, **kwargs)`` wrapped by
    each of ``wrappers`` in order. The stored reward is ``clip(scale * normalize(r),
    -reward_clip, reward_clip)``, each step optional. The logged returns (``episodic_return``,
    evaluation) stay the env's own, so runs with and without a transform compare; Q-values are
    in the stored units."""

    kwargs: Annotated[dict[str, Any], JSON_OBJECT_FLAG] = dataclasses.field(default_factory=dict)
    """Keyword arguments of every env's constructor, a JSON object on the command line (``--env.kwargs
    '{"size": 6}'``); saved in config.json with the run, so resume, eval and sweeps make the same envs."""
    wrappers: Annotated[tuple[str, ...], tyro.conf.UseAppendAction, tyro.conf.arg(metavar="MODULE:NAME")] = ()
    """Wrappers of every env, applied in order (repeat the flag): each ``module:Name`` is a class or a
    callable that takes the env and returns the wrapped env, imported by its module."""
    reward_scale: float = 1.0
    """Multiply every reward by this (e.g. 0.01 for rewards in the hundreds)."""
    reward_clip: float | None = None
    """Clip the (normalised, scaled) reward to ``[-reward_clip, reward_clip]`` (None: no clipping;
    1 is the Atari papers' sign-like clip)."""
    normalize_reward: bool = False
    """Divide each reward by the running std of the discounted return, per seed, as gymnasium's
    ``NormalizeReward`` does (no mean is subtracted, so a reward's sign is kept)."""

    def __post_init__(self):
        if not isinstance(self.kwargs, dict) or not all(isinstance(key, str) for key in self.kwargs):
            raise TypeError(f"env.kwargs={self.kwargs!r} must be a dict of keyword arguments (str keys).")
        try:
            json.dumps(self.kwargs)
        except (TypeError, ValueError) as error:
            raise TypeError(f"env.kwargs={self.kwargs!r} must be JSON values, saved with the run ({error}).") from None
        if isinstance(self.wrappers, str) or not isinstance(self.wrappers, (tuple, list)):
            raise TypeError(f"env.wrappers={self.wrappers!r} must be a tuple of 'module:Name' strings.")
        object.__setattr__(self, "wrappers", tuple(self.wrappers))
        for wrapper in self.wrappers:
            require(
                isinstance(wrapper, str) and wrapper.count(":") == 1 and all(wrapper.split(":")),
                "env.wrappers",
                wrapper,
                "each must be 'module:Name', a class or callable of an importable module",
            )
        require_finite("reward_scale", self.reward_scale, 0.0, math.inf, lo_open=True, hi_open=True)
        if self.reward_clip is not None:
            require_finite("reward_clip", self.reward_clip, 0.0, math.inf, lo_open=True, hi_open=True)
        if not isinstance(self.normalize_reward, bool):
            raise TypeError(f"normalize_reward={self.normalize_reward!r} must be a bool.")

    @property
    def transforms(self) -> bool:
        """Whether the stored rewards differ from the env's."""
        return self.normalize_reward or self.reward_scale != 1.0 or self.reward_clip is not None


@dataclasses.dataclass(frozen=True, kw_only=True)
class LoopConfig:
    """The host training loop. Periods count env steps per seed (one vector step of ``num_envs``
    envs is ``num_envs`` steps); a period fires each time the step counter crosses a multiple."""

    learning_starts: int = 10_000
    """Env steps of pure collection before the first update."""
    train_freq: int = 10
    """Env steps between updates."""
    gradient_steps: int = 1
    """Gradient steps per update (each on a fresh batch)."""
    log_every: int = 10_000
    """Env steps between fetching training metrics from the device."""
    eval_every: int = 50_000
    """Env steps between evaluations (0: evaluate only at the end)."""
    eval_episodes: int = 10
    """Evaluation episodes per seed (run in parallel envs)."""
    eval_epsilon: float = 0.0
    """Epsilon of the evaluation policy (0: greedy)."""
    host_acting: bool = True
    """MLP networks act in numpy on the host (no jitted call per env step; ``jaxdqn.agent.host_forward``);
    off (``--loop.no-host-acting``), every network acts with a jitted call on device."""

    def __post_init__(self):
        require_int("learning_starts", self.learning_starts, 0)
        require_int("train_freq", self.train_freq, 1)
        require_int("gradient_steps", self.gradient_steps, 1)
        require_int("log_every", self.log_every, 1)
        require_int("eval_every", self.eval_every, 0)
        require_int("eval_episodes", self.eval_episodes, 1)
        require_finite("eval_epsilon", self.eval_epsilon, 0.0, 1.0)


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """A whole multi-seed training run."""

    env_id: str = "CartPole-v1"
    """Gymnasium environment id (Discrete actions; Box or Discrete observations); ``module:Id``
    imports ``module`` first, which registers ``Id``, as ``gymnasium.make`` does."""
    num_seeds: int = 8
    """Independent seeds trained side by side in one process (vmapped)."""
    num_envs: int = 1
    """Environments per seed."""
    total_steps: int = 500_000
    """Env steps per seed."""
    seed: int = 1
    """Run seed: seed s of the run uses key fold_in(key(seed), s) and env seeds derived from it."""
    first_seed: int = 0
    """Index of the run's first seed: it trains seeds first_seed .. first_seed + num_seeds - 1,
    each with the key, envs and row labels it has in a run of more seeds. So seeds can be added
    to a comparison later, or one run's seeds trained as separate runs, and the runs add up."""
    out: str | None = None
    """Output folder for config.json, metrics.jsonl, summary.json and checkpoints/ (None: write
    nothing)."""
    schedule_steps: int | None = None
    """Env steps per seed over which the schedules (epsilon, beta) run (None: ``total_steps``).
    A resumed run given a new ``total_steps`` keeps the horizon it started with."""
    checkpoint_every: int = 50_000
    """Env steps between checkpoints in ``out/checkpoints`` (0: only at the end; needs ``out``)."""
    checkpoint_keep: int = 2
    """Checkpoints kept (the oldest are deleted)."""
    tensorboard: bool = False
    """Also write TensorBoard scalars to ``out/tensorboard`` (needs ``out`` and tensorboardX)."""
    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    network: NetworkConfig = dataclasses.field(default_factory=NetworkConfig)
    optim: OptimizerConfig = dataclasses.field(default_factory=OptimizerConfig)
    agent: AgentConfig = dataclasses.field(default_factory=AgentConfig)
    replay: ReplayConfig = dataclasses.field(default_factory=ReplayConfig)
    explore: ExplorationConfig = dataclasses.field(default_factory=ExplorationConfig)
    loop: LoopConfig = dataclasses.field(default_factory=LoopConfig)

    def __post_init__(self):
        if not isinstance(self.env_id, str) or not self.env_id:
            raise TypeError(f"env_id={self.env_id!r} must be a non-empty gymnasium id such as 'CartPole-v1'.")
        require_int("num_seeds", self.num_seeds, 1)
        require_int("num_envs", self.num_envs, 1)
        require_int("total_steps", self.total_steps, 1)
        require_int("seed", self.seed, 0)
        require_int("first_seed", self.first_seed, 0)
        if self.schedule_steps is not None:
            require_int("schedule_steps", self.schedule_steps, 1)
        require_int("checkpoint_every", self.checkpoint_every, 0)
        require_int("checkpoint_keep", self.checkpoint_keep, 1)
        self.explore.resolved(self.network.noisy)  # validates the epsilons this network will use
        if not isinstance(self.tensorboard, bool):
            raise TypeError(f"tensorboard={self.tensorboard!r} must be a bool.")
        require(self.out is not None or not self.tensorboard, "tensorboard", True, "it needs out= (a run folder)")
        rows = self.replay.capacity * self.num_envs
        require(
            self.replay.batch_size <= rows,
            "batch_size",
            self.replay.batch_size,
            f"must be <= the replay's rows per seed, capacity * num_envs = {rows}",
        )
        require(
            self.loop.learning_starts >= self.replay.batch_size,
            "learning_starts",
            self.loop.learning_starts,
            f"must be >= batch_size={self.replay.batch_size} so the first batch has data",
        )
        require(
            self.total_steps >= self.num_envs,
            "total_steps",
            self.total_steps,
            f"must be >= num_envs={self.num_envs} (one vector step)",
        )

    @property
    def schedule_horizon(self) -> int:
        """Env steps per seed the schedules run over."""
        return self.total_steps if self.schedule_steps is None else self.schedule_steps


# sweep name -> (TrainConfig section, field): the config fields a sweep may vary per member (where
# each lives in a member's state: ``jaxdqn.host.training.STATE_PATHS``)
SWEEPABLE = {
    "learning_rate": ("optim", "learning_rate"),
    "max_grad_norm": ("optim", "max_grad_norm"),
    "gamma": ("replay", "gamma"),
    "start_e": ("explore", "start_e"),
    "end_e": ("explore", "end_e"),
    "start_temperature": ("explore", "start_temperature"),
    "end_temperature": ("explore", "end_temperature"),
    "start_eta": ("explore", "start_eta"),
    "end_eta": ("explore", "end_eta"),
    "exploration_fraction": ("explore", "exploration_fraction"),
    "count_beta": ("explore", "count_beta"),
    "tau": ("agent", "tau"),
    "target_update_period": ("agent", "target_update_period"),
    "huber_delta": ("agent", "huber_delta"),
    "alpha": ("replay", "alpha"),
    "beta0": ("replay", "beta0"),
}


def with_hyper(cfg: TrainConfig, values: dict) -> TrainConfig:
    """``cfg`` with the ``SWEEPABLE`` fields named in ``values`` replaced (validated as usual).
    Other names (a learner's own ``learner.NAME`` values) hold no config field and are left out."""
    sections: dict[str, dict] = {}
    for name, value in values.items():
        if name not in SWEEPABLE:
            continue
        section, field = SWEEPABLE[name]
        sections.setdefault(section, {})[field] = value
    return dataclasses.replace(
        cfg, **{section: dataclasses.replace(getattr(cfg, section), **fields) for section, fields in sections.items()}
    )


SECTIONS = {
    "env": EnvConfig,
    "network": NetworkConfig,
    "optim": OptimizerConfig,
    "agent": AgentConfig,
    "replay": ReplayConfig,
    "explore": ExplorationConfig,
    "loop": LoopConfig,
}


# (section, field) of configs saved by earlier versions -> (the field's name now, value map)
RENAMED_CONFIG_FIELDS = {
    ("replay", "sampler"): ("mode", {}),
    ("explore", "actor"): ("policy", {"epsilon_greedy": "epsilon-greedy"}),
}


def renamed_fields(section: str, fields: dict) -> dict:
    """``fields`` of ``section`` with the names of earlier versions (``RENAMED_CONFIG_FIELDS``)
    replaced by today's."""
    fields = dict(fields)
    for (in_section, old), (new, values) in RENAMED_CONFIG_FIELDS.items():
        if in_section == section and old in fields:
            value = fields.pop(old)
            fields[new] = values.get(value, value) if isinstance(value, str) else value
    return fields


def train_config_from_dict(data: dict) -> TrainConfig:
    """Rebuild a ``TrainConfig`` from ``dataclasses.asdict`` output (e.g. a saved config.json,
    also one of an earlier version whose fields were renamed since); validation runs as usual,
    an unknown field raises ``ValueError`` naming it."""
    try:
        sections = {name: cls(**renamed_fields(name, data[name])) for name, cls in SECTIONS.items() if name in data}
        return TrainConfig(**{**data, **sections})
    except TypeError as error:
        if "unexpected keyword argument" in str(error):
            raise ValueError(f"saved config does not match this jaxdqn version: {error}") from error
        raise


def config_differences(a: dict, b: dict, *, shared_only: bool = False, prefix: str = "") -> list[str]:
    """The dotted names (``optim.learning_rate``) of the fields in which two configs, as dicts
    (``dataclasses.asdict``, a ``config.json``), differ, sorted. ``shared_only``: over the fields
    both have, so that a field added since (its default keeping the old behaviour) is no difference."""
    keys = a.keys() & b.keys() if shared_only else a.keys() | b.keys()
    differ = []
    for key in sorted(keys):
        if isinstance(a.get(key), dict) and isinstance(b.get(key), dict):
            differ += config_differences(a[key], b[key], shared_only=shared_only, prefix=f"{prefix}{key}.")
        elif a.get(key) != b.get(key):
            differ.append(f"{prefix}{key}")
    return differ


@dataclasses.dataclass(frozen=True, kw_only=True)
class TabularConfig:
    """A multi-seed tabular run (``jaxdqn tabular``, ``jaxdqn.host.tabular``): a ``[states,
    actions]`` table per seed on an env with ``Discrete`` observations. Periods count env steps."""

    env_id: str = "FrozenLake-v1"
    """Gymnasium id of an env with Discrete observations and actions (toy-text envs)."""
    algo: Literal["q-learning", "sarsa", "expected-sarsa", "double-q"] = "q-learning"
    """The update (``jaxdqn.tabular``)."""
    num_seeds: int = 8
    """Independent seeds, vmapped in one process."""
    total_steps: int = 100_000
    """Env steps per seed."""
    seed: int = 1
    """Run seed (envs and exploration uniforms of seed ``s`` follow from it and ``s``)."""
    out: str | None = None
    """Output folder for config.json, metrics.jsonl, summary.json and tables.npy (None: none)."""
    gamma: float = 0.99
    """Discount factor."""
    alpha: float = 0.1
    """Step size: ``alpha / n(s, a)**alpha_exponent`` at the pair's ``n``-th update."""
    alpha_exponent: float = 0.0
    """0: a constant step size; in (0.5, 1]: decaying as the Robbins-Monro conditions ask."""
    q_init: float = 0.0
    """Initial value of every entry (optimistic when above the returns)."""
    policy: Literal["epsilon-greedy", "boltzmann"] = "epsilon-greedy"
    """The acting policy (``jaxdqn.policy``)."""
    start_e: float = 1.0
    """Epsilon at step 0."""
    end_e: float = 0.05
    """Epsilon after the decay."""
    start_temperature: float = 1.0
    """Boltzmann temperature at step 0."""
    end_temperature: float = 0.01
    """Boltzmann temperature after the decay."""
    exploration_fraction: float = 0.5
    """Fraction of ``total_steps`` over which the policy's value decays."""
    schedule: Literal["linear", "exponential"] = "linear"
    """Shape of the decay."""
    eval_every: int = 10_000
    """Env steps between greedy evaluations (0: only at the end)."""
    eval_episodes: int = 100
    """Evaluation episodes per seed."""

    def __post_init__(self):
        if not isinstance(self.env_id, str) or not self.env_id:
            raise TypeError(f"env_id={self.env_id!r} must be a non-empty gymnasium id such as 'FrozenLake-v1'.")
        algos = ("q-learning", "sarsa", "expected-sarsa", "double-q")
        require(self.algo in algos, "algo", self.algo, f"choose one of {algos}")
        policies = ("epsilon-greedy", "boltzmann")
        require(self.policy in policies, "policy", self.policy, f"choose one of {policies}")
        require_int("num_seeds", self.num_seeds, 1)
        require_int("total_steps", self.total_steps, 1)
        require_int("seed", self.seed, 0)
        require_finite("gamma", self.gamma, 0.0, 1.0)
        require_finite("alpha", self.alpha, 0.0, 1.0, lo_open=True)
        require_finite("alpha_exponent", self.alpha_exponent, 0.0, 1.0)
        require_finite("q_init", self.q_init, -math.inf, math.inf, lo_open=True, hi_open=True)
        for name in ("start_e", "end_e"):
            require_finite(name, getattr(self, name), 0.0, 1.0)
        for name in ("start_temperature", "end_temperature"):
            require_finite(name, getattr(self, name), 0.0, math.inf, hi_open=True)
        require_schedule(self)
        require_int("eval_every", self.eval_every, 0)
        require_int("eval_episodes", self.eval_episodes, 1)
