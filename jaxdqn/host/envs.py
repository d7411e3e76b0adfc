"""Host side: S seeds x E envs of one gymnasium id (per sweep setting), stepped outside ``jit``.

All envs of a run live in ONE gymnasium vector env: jaxdqn's per-env-seeded numpy CartPole
(``jaxdqn.host.vector_cartpole``) for CartPole ids with at least 4 envs, since its cost per call is
nearly flat in the number of envs; ``OneEnv`` for a single env (the step without
``SyncVectorEnv``'s batching of one result); ``SyncVectorEnv`` otherwise. Arrays are reshaped to
``[S, E, ...]``. Env ``j`` of member ``(setting k, seed i)`` is seeded with ``seed + i * E + j``
whatever the other members, so a seed's env stream is a function of ``(seed, i)`` alone: the
same in a run of 2 seeds or 64, in a sweep, and in a multi-host run. The autoreset mode is fixed
to NEXT_STEP: the step after an episode end is a reset step whose action is ignored, and the
core marks that row RESET so it is never stored as a transition (see ``jaxdqn.replay.ring``). Atari
ids get the Nature-DQN preprocessing of ``jaxdqn.host.atari`` in every env (training envs: a life
loss ends the episode but not the game, rewards clipped; evaluation envs: full games, raw
score) and ``frame_stack = 4``; ale-py's own vector env (which skips that preprocessing) is
never used.
"""

from __future__ import annotations

import difflib
import functools
import importlib
import pickle
import typing

import gymnasium as gym
import numpy as np
from gymnasium.utils import EzPickle
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from jaxdqn.config import EnvConfig
from jaxdqn.host import atari, toy_envs, vector_cartpole


def import_module_of(field: str, value: str, module_name: str):
    """Import ``module_name``, named by ``field=value``; ``ValueError`` naming the module and why
    when it cannot be imported (not installed, not on ``PYTHONPATH``, or failing as it runs)."""
    try:
        return importlib.import_module(module_name)
    except ImportError as error:
        raise ValueError(
            f"{field}={value!r}: module {module_name!r} cannot be imported ({type(error).__name__}: {error}); "
            "is it installed, or on PYTHONPATH?"
        ) from error
    except Exception as error:
        raise ValueError(
            f"{field}={value!r}: importing module {module_name!r} failed ({type(error).__name__}: {error})."
        ) from error


def load_object(field: str, path: str):
    """The object ``path = "module:Name"`` names (``Name`` may be dotted), importing its module;
    ``ValueError`` naming the module or the name otherwise."""
    module_name, _, name = path.partition(":")
    module = import_module_of(field, path, module_name)
    try:
        return functools.reduce(getattr, name.split("."), module)
    except AttributeError:
        close = difflib.get_close_matches(name, [n for n in dir(module) if not n.startswith("_")], n=3, cutoff=0.5)
        hint = f" Close names: {', '.join(close)}." if close else ""
        raise ValueError(f"{field}={path!r}: module {module_name!r} has no {name!r}.{hint}") from None


def registered_id(env_id: str) -> str:
    """The gymnasium id of ``env_id``: ``module:Id`` imports ``module`` first, which registers
    ``Id`` (as ``gymnasium.make`` does), and is ``Id``; any other id is itself."""
    module_name, colon, name = env_id.partition(":")
    if not colon:
        return env_id
    import_module_of("env_id", env_id, module_name)
    return name


def check_env_id(env_id: str) -> str:
    """The registered gymnasium id of ``env_id`` (``registered_id``); ``ValueError`` for an
    unregistered id, listing close registered ids. ``MinAtar/`` and Atari (``ALE/``,
    ``*NoFrameskip*``) ids register their package's envs first, ``jaxdqn/`` ids jaxdqn's own
    (``jaxdqn.host.toy_envs``)."""
    given, env_id = env_id, registered_id(env_id)
    if env_id.startswith(toy_envs.NAMESPACE):
        toy_envs.register()
    if env_id.startswith("MinAtar/") and env_id not in gym.registry:
        try:
            import minatar.gym
        except ImportError as error:
            raise ValueError(
                f"env_id={env_id!r} needs the minatar package, which is not installed; pip install -e '.[minatar]'."
            ) from error
        minatar.gym.register_envs()
    if (env_id.startswith("ALE/") or "NoFrameskip" in env_id) and env_id not in gym.registry:
        atari.register_envs(env_id)
    if env_id in gym.registry:
        return env_id
    close = difflib.get_close_matches(env_id, list(gym.registry), n=5, cutoff=0.5)
    hint = f" Close matches: {', '.join(close)}." if close else ""
    imported = f" (module {given.partition(':')[0]!r} was imported but did not register it)" if given != env_id else ""
    raise ValueError(f"env_id={given!r} is not a registered gymnasium environment{imported}.{hint}")


def check_spaces(env_id: str, observation_space: gym.Space, action_space: gym.Space) -> None:
    """DQN needs ``Discrete`` actions and a ``Box`` or ``Discrete`` observation."""
    if isinstance(action_space, gym.spaces.Box):
        raise ValueError(
            f"env_id={env_id!r} has a continuous action space {action_space}; jaxdqn's value-based methods "
            "need a Discrete action space. Use an actor-critic method (SAC, TD3, PPO) for continuous control, "
            "or discretise its actions with a wrapper of your own: --env.wrappers module:Name (EnvConfig.wrappers)."
        )
    if not isinstance(action_space, gym.spaces.Discrete):
        raise ValueError(f"env_id={env_id!r} has action space {action_space}; jaxdqn needs gymnasium.spaces.Discrete.")
    if not isinstance(observation_space, (gym.spaces.Box, gym.spaces.Discrete)):
        raise ValueError(
            f"env_id={env_id!r} has observation space {observation_space}; jaxdqn needs gymnasium.spaces.Box or "
            "Discrete (wrap Dict/Tuple observations, e.g. with gymnasium.wrappers.FlattenObservation)."
        )


# The numpy-vectorised CartPole's cost per call is nearly flat in the number of envs, while
# SyncVectorEnv's grows with it; they break even at about 4 envs (benchmarks/vector_envs.py).
NUMPY_VECTOR_MIN_ENVS = 4


def missing_dependency(env_id: str, error: Exception) -> ValueError:
    return ValueError(
        f"env_id={env_id!r} needs a package that is not installed ({error}); "
        "install jaxdqn's extra for it, e.g. pip install -e '.[box2d]' for LunarLander."
    )


def wrapped(env: gym.Env, wrappers: tuple[str, ...]) -> gym.Env:
    """``env`` wrapped by each ``module:Name`` of ``wrappers`` in order (a class or a callable
    taking the env); ``ValueError`` naming the wrapper that cannot be loaded, fails or does not
    return a ``gymnasium.Env``."""
    for path in wrappers:
        wrapper = load_object("env.wrappers", path)
        if not callable(wrapper):
            raise ValueError(f"env.wrappers={path!r} is a {type(wrapper).__name__}, not a class or callable.")
        try:
            env = wrapper(env)
        except Exception as error:
            raise ValueError(f"env.wrappers={path!r} failed on the env ({type(error).__name__}: {error}).") from error
        if not isinstance(env, gym.Env):
            raise ValueError(f"env.wrappers={path!r} returned a {type(env).__name__}, not a gymnasium.Env.")
    return env


def make_env(
    env_id: str, training: bool = True, *, env_cfg: EnvConfig | None = None, render_mode: str | None = None
) -> gym.Env:
    """One env of ``env_id`` as ``HostEnvs`` makes each: ``gym.make(env_id, **env_cfg.kwargs)``
    (with ``render_mode`` if given), wrapped by ``env_cfg.wrappers`` in order, then Atari's
    preprocessing for Atari ids. Kwargs its constructor rejects raise ``ValueError`` naming them."""
    env_id = check_env_id(env_id)
    given, wrappers = (env_cfg.kwargs, env_cfg.wrappers) if env_cfg else ({}, ())
    make_kwargs = {**given, **({"render_mode": render_mode} if render_mode else {})}
    try:
        if atari.is_atari(env_id):
            env = gym.make(env_id, **atari.base_kwargs(env_id), **make_kwargs)
            return atari.preprocess(wrapped(env, wrappers), training)
        env = gym.make(env_id, **make_kwargs)
    except gym.error.DependencyNotInstalled as error:
        raise missing_dependency(env_id, error) from error
    except TypeError as error:
        if not given:
            raise
        raise ValueError(
            f"env.kwargs={given!r}: the constructor of {env_id} rejects them ({error}); "
            "give only the keyword arguments it takes."
        ) from error
    return wrapped(env, wrappers)


class OneEnv(gym.vector.VectorEnv):
    """One env as a NEXT_STEP vector env of size 1: ``SyncVectorEnv``'s observations, rewards,
    flags and seeding for one env, without its per-step batching of one env's results, which
    costs about half as much again as the env step itself."""

    def __init__(self, env: gym.Env):
        self.envs = [env]  # as SyncVectorEnv names them (HostEnvs.get_state looks at them)
        self.num_envs = 1
        self.metadata = {**env.metadata, "autoreset_mode": AutoresetMode.NEXT_STEP}
        self.single_observation_space, self.single_action_space = env.observation_space, env.action_space
        self.observation_space = batch_space(env.observation_space, 1)
        self.action_space = batch_space(env.action_space, 1)
        self.needs_reset = False  # the last step ended the episode: the next one resets

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        """``seed``: an int or a list of one (as ``SyncVectorEnv`` takes them)."""
        obs, info = self.envs[0].reset(seed=seed[0] if isinstance(seed, list) else seed, options=options)
        self.needs_reset = False
        return np.asarray(obs)[None], info

    def step(self, actions):
        """``actions [1]`` -> obs ``[1, ...]``, reward ``[1]`` float64, terminated, truncated
        ``[1]`` bool, info; the step after an episode's end resets it (reward 0, no flags) and
        ignores its action."""
        reward: typing.SupportsFloat
        if self.needs_reset:
            (obs, info), reward, terminated, truncated = self.envs[0].reset(), 0.0, False, False
        else:
            obs, reward, terminated, truncated, info = self.envs[0].step(actions[0])
        self.needs_reset = bool(terminated or truncated)
        flags = np.array([terminated]), np.array([truncated])
        # [None] rather than np.expand_dims, whose Python wrapper is a sizeable part of a step
        return np.asarray(obs)[None], np.array([reward], np.float64), *flags, info

    def close_extras(self, **kwargs):
        self.envs[0].close()


def make_vector_env(
    env_id: str, total: int, training: bool = True, env_cfg: EnvConfig | None = None
) -> gym.vector.VectorEnv:
    """``total`` envs of ``env_id`` (each ``make_env``'s) as one NEXT_STEP vector env whose env
    ``j`` is seeded by ``reset(seed=[...])``'s entry ``j`` alone (the numpy CartPole where it pays
    and the envs are plain, ``OneEnv`` for one env, else ``SyncVectorEnv``; Atari envs
    preprocessed for ``training`` or evaluation, see ``jaxdqn.host.atari``)."""
    made = functools.partial(make_env, env_id, training, env_cfg=env_cfg)
    try:
        plain = env_cfg is None or (not env_cfg.kwargs and not env_cfg.wrappers)
        if plain and vector_cartpole.is_cartpole(env_id) and total >= NUMPY_VECTOR_MIN_ENVS:
            vec = vector_cartpole.make(env_id, total)
        elif total == 1:
            vec = OneEnv(made())
        else:
            # copy=False: it hands out its own observation buffer, which HostEnvs copies once
            # (its deepcopy is a large part of a small env's step)
            vec = gym.vector.SyncVectorEnv(
                [made] * total,
                autoreset_mode=AutoresetMode.NEXT_STEP,
                copy=False,
            )
    except gym.error.DependencyNotInstalled as error:
        raise missing_dependency(env_id, error) from error
    if vec.metadata.get("autoreset_mode") != AutoresetMode.NEXT_STEP:
        vec.close()
        raise ValueError(f"env_id={env_id!r}: its vector env does not use NEXT_STEP autoreset, which jaxdqn needs.")
    return vec


def check_same_observations(env_id: str, training: gym.Space, evaluation: gym.Space) -> None:
    """Raise ``ValueError`` unless the evaluation envs' single observation space is the
    training envs' (the network was built for the latter)."""
    if training != evaluation:
        raise ValueError(
            f"env_id={env_id!r}: the evaluation envs observe {evaluation}, the training envs {training}; "
            "both must give the same observations (same preprocessing, layout and dtype)."
        )


def frame_stack_of(env_id: str) -> int:
    """Frames stacked on the observation's last axis: ``atari.FRAME_STACK`` for Atari ids
    (``jaxdqn.host.atari``'s preprocessing), else 1."""
    return atari.FRAME_STACK if atari.is_atari(env_id) else 1


def host_obs_dtype(space: gym.Space):
    """uint8 frames and bool grids keep their dtype (the network scales them on device), a
    Discrete observation (a state's index) becomes int32; any other observation float32."""
    if isinstance(space, gym.spaces.Discrete):
        return np.int32
    return space.dtype if space.dtype in (np.uint8, np.bool_) else np.float32


class HostEnvs:
    """``groups * num_seeds * num_envs`` NEXT_STEP envs in one vector env, with
    ``[groups * num_seeds, E, ...]`` arrays. Each env is ``make_env(env_id, env_cfg=env_cfg)``'s:
    ``env_cfg`` (a ``TrainConfig.env``) gives its constructor's kwargs and its wrappers.

    Member ``(group k, seed i)`` (row ``k * num_seeds + i``) sees the env stream of seed ``i``
    of a plain run: its env ``j`` is seeded with ``seed + (first_seed + i) * num_envs + j`` in
    every group (``env_seeds``), and ``row_seeds [M]`` holds its seed ``first_seed + i``.
    Observations are cast to float32 unless they are uint8 frames or bool grids
    (``host_obs_dtype``); rewards are float32, flags bool. ``training=False`` builds evaluation
    envs (for Atari: full games, unclipped rewards). ``first_seed``: these are the envs of seeds
    ``first_seed ..`` of a larger run (one process of a multi-host run, a run in parts).
    """

    def __init__(
        self,
        env_id: str,
        num_seeds: int,
        num_envs: int,
        seed: int,
        groups: int = 1,
        training: bool = True,
        first_seed: int = 0,
        env_cfg: EnvConfig | None = None,
    ):
        env_id = check_env_id(env_id)
        self.shape = (groups * num_seeds, num_envs)
        self.seed = seed
        self.env_offsets = np.tile(np.arange(first_seed * num_envs, (first_seed + num_seeds) * num_envs), groups)
        self.row_seeds = np.tile(np.arange(first_seed, first_seed + num_seeds), groups)  # each row's seed
        total = groups * num_seeds * num_envs
        self.vec = make_vector_env(env_id, total, training, env_cfg)
        self.frame_stack = frame_stack_of(env_id)
        self.observation_space = self.vec.single_observation_space
        check_spaces(env_id, self.observation_space, self.vec.single_action_space)
        self.num_actions = int(typing.cast(gym.spaces.Discrete, self.vec.single_action_space).n)
        self.obs_dtype = host_obs_dtype(self.observation_space)
        self.obs_shape: tuple[int, ...] = tuple(self.observation_space.shape or ())
        # a Discrete observation is a state's index: the network one-hot encodes it
        space = self.observation_space
        self.num_states = int(space.n) if isinstance(space, gym.spaces.Discrete) else None

    def env_seeds(self, seed: int) -> list[int]:
        """Each env's reset seed for the run seed ``seed``: ``seed`` + its index in its group's
        plain run."""
        return [seed + int(offset) for offset in self.env_offsets]

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Reset every env; ``seed`` (default: the constructor's) seeds each one (``env_seeds``)."""
        seeds = typing.cast(typing.Any, self.env_seeds(self.seed if seed is None else seed))  # one per env
        return self._split(self.vec.reset(seed=seeds)[0])

    def step(self, actions: np.ndarray):
        """``actions [M, E]`` -> obs ``[M, E, ...]``, reward, terminated, truncated ``[M, E]``."""
        obs, reward, terminated, truncated = self.vec.step(np.asarray(actions).reshape(-1))[:4]
        s = self.shape
        return self._split(obs), reward.astype(np.float32).reshape(s), terminated.reshape(s), truncated.reshape(s)

    def _split(self, obs) -> np.ndarray:
        """A copy (a vector env may reuse its buffer on the next step) as ``[M, E, *obs]``."""
        return np.array(obs, self.obs_dtype).reshape(*self.shape, *self.obs_shape)

    def get_state(self) -> bytes | None:
        """The vector env's state as a pickle (everything but its env factories), or ``None``
        where it cannot be pickled; ``set_state`` puts it back.

        Envs built on ``gymnasium.utils.EzPickle`` (Box2D, MuJoCo, Atari) pickle their
        constructor arguments, not their state, so they count as not picklable.
        """
        singles = getattr(self.vec, "envs", [self.vec])
        if any(isinstance(env.unwrapped, EzPickle) for env in singles):
            return None
        try:
            return pickle.dumps({name: value for name, value in vars(self.vec).items() if name != "env_fns"})
        except (pickle.PicklingError, TypeError, AttributeError, ValueError):
            return None

    def set_state(self, state: bytes) -> None:
        vars(self.vec).update(pickle.loads(state))

    def close(self) -> None:
        self.vec.close()
