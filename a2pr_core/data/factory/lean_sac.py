"""Lean SAC: the zoo's behavior-policy trainer on a2pr's own torch pieces.

The algorithm and hyperparameters are stable-baselines3's SAC (Haarnoja et al. 2018, with the
auto-tuned entropy temperature, target entropy ``-act_dim``, one gradient step per env step, the
update order of SB3's ``SAC.train``), written for one CPU thread:

- the twin critics are one stacked module (weights ``[2, in, out]``), so both critics' layers
  are one batched matmul (``baddbmm``) forward and backward;
- Adam is the fused kernel (``make_adam``), stepped through ``optimizer_step``, which takes the
  gradient of each loss w.r.t. its own network only (no critic weight gradients under the actor
  loss);
- losses are accumulated as tensors and read only at a snapshot (no per-step ``.item()``);
- the replay buffer is preallocated numpy arrays that are never overwritten: it holds the
  whole run, which is what D4RL's medium-replay is.

Everything random comes from the seed: network init (``seeded_init``), one torch generator
(policy noise), one numpy generator (warm-up actions, batch indices), and the reset seed of
episode ``k`` (``episode_seed(seed, k)``). A checkpoint holds all of it (networks, optimizers,
both generators, the MuJoCo integration state, the time-limit counter, the buffer), so a run
interrupted anywhere and resumed from its last checkpoint is bit for bit the run that was not
interrupted (tested). The buffer goes to disk as append-only ``.npz`` chunks, one per checkpoint.

Because the environments are deterministic, the buffer's observations and rewards are a function
of its actions and episode reset seeds: ``rebuild_replay`` replays them through MuJoCo (how the
medium-replay dataset is rebuilt without the buffer; tested bit for bit against it).
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from a2pr_core.data.factory.policies import SACActor, SACPolicy
from a2pr_core.data.paths import atomic_path
from a2pr_core.envs.tasks import make_env
from a2pr_core.torchutil import make_adam, optimizer_step, seeded_init, soft_update

logger = logging.getLogger(__name__)

CHECKPOINT_VERSION = 1
_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)
_SQUASH_EPS = 1e-6  # SB3 SquashedDiagGaussianDistribution(epsilon=1e-6)
_BUFFER_FIELDS = ("observations", "actions", "rewards", "next_observations", "terminals")


@dataclass(frozen=True)
class LeanSACConfig:
    """SB3 SAC's defaults, with rl-baselines3-zoo's MuJoCo warm-up (``learning_starts`` 10k)."""

    learning_rate: float = 3e-4
    """Adam step size of actor, critics and temperature."""
    learning_starts: int = 10_000
    """Env steps of uniform random actions before the first gradient step."""
    batch_size: int = 256
    tau: float = 0.005
    """Polyak rate of the target critics."""
    gamma: float = 0.99
    hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of the actor and of each critic."""
    init_log_alpha: float = 0.0
    """log of the initial entropy temperature (SB3's ``ent_coef='auto'`` starts at 1)."""

    def __post_init__(self) -> None:
        for name in ("learning_rate", "tau", "gamma"):
            value = getattr(self, name)
            if not 0.0 < value <= 1.0:
                raise ValueError(f"{name}: expected a value in (0, 1], got {value!r}")
        if self.batch_size <= 0 or self.learning_starts < 0:
            raise ValueError(
                f"batch_size/learning_starts: expected > 0 / >= 0, got {self.batch_size!r} / {self.learning_starts!r}"
            )

    def to_json(self) -> dict:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_json(cls, d: dict) -> LeanSACConfig:
        return cls(**{**d, "hidden": tuple(d["hidden"])})


def episode_seed(seed: int, episode: int) -> int:
    """Reset seed of the run's ``episode``-th episode (counted from 0)."""
    return int(np.random.SeedSequence([seed, 1, episode]).generate_state(1)[0])


class StackedTwinQ(nn.Module):
    """``n`` critics Q_i(s, a) as one MLP with stacked weights: each layer is one ``baddbmm``.

    Initialized like ``nn.Linear`` (uniform in +-1/sqrt(fan_in), weights and biases).
    """

    def __init__(self, in_dim: int, hidden: tuple[int, ...], n: int = 2) -> None:
        super().__init__()
        dims = [in_dim, *hidden, 1]
        self.n = n
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in itertools.pairwise(dims):
            bound = 1.0 / math.sqrt(fan_in)
            self.weights.append(nn.Parameter(torch.empty(n, fan_in, fan_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(n, 1, fan_out).uniform_(-bound, bound)))

    def forward(self, sa: torch.Tensor, *, detach_weights: bool = False) -> torch.Tensor:
        """``sa [B, in]`` -> ``[n, B, 1]``; ``detach_weights``: gradients reach ``sa`` only."""
        x = sa.unsqueeze(0).expand(self.n, -1, -1)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            if detach_weights:
                w, b = w.detach(), b.detach()
            x = torch.baddbmm(b, x, w)
            if i < last:
                x = torch.relu(x)
        return x


def sample_action(actor: SACActor, obs: torch.Tensor, eps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Reparameterized tanh-Gaussian action in [-1, 1] and its log-probability ``[B, 1]``.

    The squashing correction is SB3's ``SquashedDiagGaussianDistribution.log_prob``:
    ``- sum log(1 - tanh(u)^2 + 1e-6)``, not the exact ``log(1 - tanh(u)^2)``. The two differ
    by ~1e-6 / (1 - a^2) per dimension, and without bound where the action saturates: there
    SB3's penalty stops at ``log(1e-6)`` and its gradient w.r.t. ``u`` vanishes, while the
    exact form keeps pushing ``u`` back with a constant force (tested against SB3's ``train``).
    """
    mean, log_std = actor(obs)
    u = mean + log_std.exp() * eps
    action = torch.tanh(u)
    log_prob = (-0.5 * eps.square() - log_std - _LOG_SQRT_2PI).sum(1, keepdim=True)
    log_prob = log_prob - torch.log(1.0 - action.square() + _SQUASH_EPS).sum(1, keepdim=True)
    return action, log_prob


class ReplayBuffer:
    """Append-only numpy arrays (grown by doubling); never overwritten, so it is the whole run."""

    def __init__(self, obs_dim: int, act_dim: int, capacity: int = 65_536) -> None:
        self.n = 0
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.data = self._alloc(capacity)
        self.episode_starts: list[int] = [0]

    def _alloc(self, capacity: int) -> dict[str, np.ndarray]:
        return {
            "observations": np.zeros((capacity, self.obs_dim), np.float32),
            "actions": np.zeros((capacity, self.act_dim), np.float32),
            "rewards": np.zeros((capacity, 1), np.float32),
            "next_observations": np.zeros((capacity, self.obs_dim), np.float32),
            "terminals": np.zeros((capacity, 1), np.float32),
        }

    def _reserve(self, n: int) -> None:
        capacity = len(self.data["rewards"])
        if n <= capacity:
            return
        new = self._alloc(max(n, 2 * capacity))
        for k, v in self.data.items():
            new[k][: self.n] = v[: self.n]
        self.data = new

    def add(self, obs: np.ndarray, act: np.ndarray, reward: float, next_obs: np.ndarray, terminal: bool) -> None:
        self._reserve(self.n + 1)
        i = self.n
        d = self.data
        d["observations"][i] = obs
        d["actions"][i] = act
        d["rewards"][i, 0] = reward
        d["next_observations"][i] = next_obs
        d["terminals"][i, 0] = terminal
        self.n = i + 1

    def sample(self, rng: np.random.Generator, batch_size: int) -> tuple[torch.Tensor, ...]:
        idx = rng.integers(0, self.n, size=batch_size)
        return tuple(torch.from_numpy(self.data[k][idx]) for k in _BUFFER_FIELDS)

    def rows(self, start: int, stop: int) -> dict[str, np.ndarray]:
        return {k: v[start:stop] for k, v in self.data.items()}

    def extend(self, rows: dict[str, np.ndarray]) -> None:
        m = len(rows["rewards"])
        self._reserve(self.n + m)
        for k in _BUFFER_FIELDS:
            self.data[k][self.n : self.n + m] = rows[k]
        self.n += m


def _time_limit(env: gym.Env) -> gym.wrappers.TimeLimit:
    e = env
    while not isinstance(e, gym.wrappers.TimeLimit):
        if not hasattr(e, "env"):
            raise TypeError(f"env: {env} has no TimeLimit wrapper")
        e = e.env
    return e


def _mj_state(env: gym.Env) -> np.ndarray:
    import mujoco

    u = env.unwrapped
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(u.model, spec), np.float64)  # type: ignore[attr-defined]
    mujoco.mj_getState(u.model, u.data, state, spec)  # type: ignore[attr-defined]
    return state


def _set_mj_state(env: gym.Env, state: np.ndarray) -> None:
    import mujoco

    u = env.unwrapped
    mujoco.mj_setState(u.model, u.data, state, mujoco.mjtState.mjSTATE_INTEGRATION)  # type: ignore[attr-defined]


class LeanSAC:
    """One SAC run on one environment: ``run(until_step)`` steps it, ``save``/``load`` checkpoint it."""

    def __init__(self, env_id: str, config: LeanSACConfig, seed: int) -> None:
        self.env_id, self.config, self.seed = env_id, config, int(seed)
        self.env = make_env(env_id)
        space = self.env.action_space
        if not (isinstance(space, gym.spaces.Box) and np.all(space.low == -1.0) and np.all(space.high == 1.0)):
            raise ValueError(f"env_id: lean SAC expects actions in [-1, 1], {env_id} has {space}")
        self.obs_dim = int(np.prod(self.env.observation_space.shape or (0,)))
        self.act_dim = int(space.shape[0])

        def build() -> dict[str, nn.Module]:
            actor = SACActor(self.obs_dim, self.act_dim, config.hidden)
            critic = StackedTwinQ(self.obs_dim + self.act_dim, config.hidden)
            return {"actor": actor, "critic": critic}

        nets = seeded_init(self.seed, build)
        self.actor: SACActor = nets["actor"]  # type: ignore[assignment]
        self.critic: StackedTwinQ = nets["critic"]  # type: ignore[assignment]
        self.critic_target = StackedTwinQ(self.obs_dim + self.act_dim, config.hidden)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.tensor([config.init_log_alpha]))
        self.target_entropy = -float(self.act_dim)
        self.actor_params = list(self.actor.parameters())
        self.critic_params = list(self.critic.parameters())
        cpu = torch.device("cpu")
        self.opt_actor = make_adam(self.actor_params, config.learning_rate, cpu)
        self.opt_critic = make_adam(self.critic_params, config.learning_rate, cpu)
        self.opt_alpha = make_adam([self.log_alpha], config.learning_rate, cpu)

        self.generator = torch.Generator().manual_seed(self.seed)
        self.rng = np.random.default_rng(np.random.SeedSequence([self.seed, 2]))
        self.buffer = ReplayBuffer(self.obs_dim, self.act_dim)
        self.step = 0
        self.episode = 0
        self.episode_return = 0.0
        self.episode_returns: list[tuple[int, float]] = []  # (step it ended, return)
        self.stats = torch.zeros(4)  # summed critic loss, actor loss, alpha, entropy estimate
        self.stats_count = 0
        self.obs = self._reset()

    # -- environment -------------------------------------------------------------------------

    def _reset(self) -> np.ndarray:
        obs, _ = self.env.reset(seed=episode_seed(self.seed, self.episode))
        return np.asarray(obs, np.float32)

    @torch.no_grad()
    def _act(self) -> np.ndarray:
        if self.step < self.config.learning_starts:
            return self.rng.uniform(-1.0, 1.0, self.act_dim).astype(np.float32)
        eps = torch.randn((1, self.act_dim), generator=self.generator)
        action, _ = sample_action(self.actor, torch.from_numpy(self.obs).unsqueeze(0), eps)
        return action.numpy()[0]

    # -- learning ----------------------------------------------------------------------------

    def update(self) -> None:
        """One gradient step of temperature, critics and actor (SB3's order), then the targets."""
        c = self.config
        obs, act, rew, next_obs, term = self.buffer.sample(self.rng, c.batch_size)
        eps_pi = torch.randn((c.batch_size, self.act_dim), generator=self.generator)
        eps_next = torch.randn((c.batch_size, self.act_dim), generator=self.generator)
        action_pi, log_prob = sample_action(self.actor, obs, eps_pi)
        alpha = self.log_alpha.detach().exp()
        alpha_loss = -(self.log_alpha * (log_prob.detach() + self.target_entropy)).mean()
        optimizer_step(self.opt_alpha, [self.log_alpha], alpha_loss)

        with torch.no_grad():
            next_action, next_log_prob = sample_action(self.actor, next_obs, eps_next)
            q_next = self.critic_target(torch.cat([next_obs, next_action], 1)).min(0).values
            target = rew + (1.0 - term) * c.gamma * (q_next - alpha * next_log_prob)
        q = self.critic(torch.cat([obs, act], 1))
        critic_loss = 0.5 * (q - target).square().mean(dim=(1, 2)).sum()
        optimizer_step(self.opt_critic, self.critic_params, critic_loss)

        q_pi = self.critic(torch.cat([obs, action_pi], 1), detach_weights=True).min(0).values
        actor_loss = (alpha * log_prob - q_pi).mean()
        optimizer_step(self.opt_actor, self.actor_params, actor_loss)
        soft_update(self.critic_target, self.critic, c.tau)
        self.stats += torch.stack([critic_loss.detach(), actor_loss.detach(), alpha[0], -log_prob.detach().mean()])
        self.stats_count += 1

    def run(self, until_step: int, on_step: Callable[[LeanSAC], None] | None = None) -> None:
        """Collect and learn until ``self.step == until_step``; ``on_step`` after every step."""
        env, buf = self.env, self.buffer
        while self.step < until_step:
            action = self._act()
            next_obs, reward, terminated, truncated, _ = env.step(action)
            next_obs = np.asarray(next_obs, np.float32)
            buf.add(self.obs, action, float(reward), next_obs, bool(terminated))
            self.episode_return += float(reward)
            self.step += 1
            if terminated or truncated:
                self.episode_returns.append((self.step, self.episode_return))
                self.episode += 1
                self.episode_return = 0.0
                buf.episode_starts.append(buf.n)
                self.obs = self._reset()
            else:
                self.obs = next_obs
            if self.step > self.config.learning_starts:  # SB3 trains once num_timesteps > learning_starts
                self.update()
            if on_step is not None:
                on_step(self)

    def read_stats(self) -> dict[str, float]:
        """Mean losses since the last read (one sync), then reset."""
        if not self.stats_count:
            return {}
        s = (self.stats / self.stats_count).tolist()
        self.stats.zero_()
        self.stats_count = 0
        return {"critic_loss": s[0], "actor_loss": s[1], "alpha": s[2], "entropy": s[3]}

    def policy(self) -> SACPolicy:
        """A copy of the current actor as a deterministic batched policy."""
        actor = SACActor(self.obs_dim, self.act_dim, self.config.hidden)
        actor.load_state_dict(self.actor.state_dict())
        actor.eval()
        return SACPolicy(actor, -np.ones(self.act_dim), np.ones(self.act_dim))

    # -- checkpoints -------------------------------------------------------------------------

    def save(self, ckpt_root: Path, buffer_dir: Path, extra: dict | None = None) -> Path:
        """Write a checkpoint of the run at ``self.step``; returns its directory.

        Order: the buffer rows since the previous chunk, the checkpoint directory, then the
        ``latest.json`` pointer (atomically). A crash at any point leaves the previous
        checkpoint valid; ``load`` ignores chunks past it.
        """
        buffer_dir.mkdir(parents=True, exist_ok=True)
        saved = _buffer_chunks(buffer_dir)
        start = saved[-1][1] if saved else 0
        if start > self.buffer.n:
            raise RuntimeError(f"buffer chunks in {buffer_dir} go past this run's {self.buffer.n} rows")
        if start < self.buffer.n:
            chunk = buffer_dir / f"rows_{start:08d}_{self.buffer.n:08d}.npz"
            with atomic_path(chunk) as tmp, open(tmp, "wb") as fh:
                np.savez(fh, **self.buffer.rows(start, self.buffer.n))  # type: ignore[arg-type]
        ckpt = ckpt_root / f"step_{self.step:08d}"
        ckpt.mkdir(parents=True, exist_ok=True)
        tensors = {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "opt_actor": self.opt_actor.state_dict(),
            "opt_critic": self.opt_critic.state_dict(),
            "opt_alpha": self.opt_alpha.state_dict(),
            "generator": self.generator.get_state(),
            "mj_state": torch.from_numpy(_mj_state(self.env)),
            "obs": torch.from_numpy(self.obs.copy()),
            "stats": self.stats.clone(),
        }
        with atomic_path(ckpt / "tensors.pt") as tmp:
            torch.save(tensors, tmp)
        meta = {
            "checkpoint_version": CHECKPOINT_VERSION,
            "env_id": self.env_id,
            "seed": self.seed,
            "config": self.config.to_json(),
            "step": self.step,
            "episode": self.episode,
            "episode_return": self.episode_return,
            "elapsed_steps": _time_limit(self.env)._elapsed_steps,
            "episode_returns": self.episode_returns,
            "stats_count": self.stats_count,
            "rng": self.rng.bit_generator.state,
            "buffer_rows": self.buffer.n,
            "episode_starts": self.buffer.episode_starts,
            "extra": extra or {},
        }
        with atomic_path(ckpt / "meta.json") as tmp:
            tmp.write_text(json.dumps(meta))
        with atomic_path(ckpt_root / "latest.json") as tmp:
            tmp.write_text(json.dumps({"step": self.step, "dir": ckpt.name}))
        for old in ckpt_root.glob("step_*"):  # keep this checkpoint and the one before
            if old.is_dir() and old.name < ckpt.name and old.name != _previous(ckpt_root, ckpt.name):
                shutil.rmtree(old, ignore_errors=True)
        return ckpt

    @classmethod
    def load(cls, ckpt_root: Path, buffer_dir: Path) -> tuple[LeanSAC, dict]:
        """The run of the latest checkpoint under ``ckpt_root``, and its ``extra`` dict."""
        pointer = json.loads((ckpt_root / "latest.json").read_text())
        ckpt = ckpt_root / pointer["dir"]
        meta = json.loads((ckpt / "meta.json").read_text())
        if meta["checkpoint_version"] != CHECKPOINT_VERSION:
            raise ValueError(f"{ckpt}: checkpoint_version {meta['checkpoint_version']}, expected {CHECKPOINT_VERSION}")
        run = cls(meta["env_id"], LeanSACConfig.from_json(meta["config"]), meta["seed"])
        t = torch.load(ckpt / "tensors.pt", weights_only=True)
        run.actor.load_state_dict(t["actor"])
        run.critic.load_state_dict(t["critic"])
        run.critic_target.load_state_dict(t["critic_target"])
        with torch.no_grad():
            run.log_alpha.copy_(t["log_alpha"])
        run.opt_actor.load_state_dict(t["opt_actor"])
        run.opt_critic.load_state_dict(t["opt_critic"])
        run.opt_alpha.load_state_dict(t["opt_alpha"])
        run.generator.set_state(t["generator"])
        run.stats = t["stats"].clone()
        run.stats_count = int(meta["stats_count"])
        run.rng.bit_generator.state = meta["rng"]
        run.step, run.episode = int(meta["step"]), int(meta["episode"])
        run.episode_return = float(meta["episode_return"])
        run.episode_returns = [(int(s), float(r)) for s, r in meta["episode_returns"]]
        rows = int(meta["buffer_rows"])
        loaded = 0
        for start, stop, path in _buffer_chunks(buffer_dir):
            if start >= rows:  # written by a checkpoint that did not finish
                path.unlink()
                continue
            if start != loaded or stop > rows:
                raise ValueError(
                    f"{path}: buffer chunk [{start}, {stop}) does not continue [0, {loaded}) of a {rows}-row checkpoint"
                )
            with np.load(path) as z:
                run.buffer.extend({k: z[k] for k in _BUFFER_FIELDS})
            loaded = stop
        if loaded != rows:
            raise ValueError(f"{buffer_dir}: buffer chunks hold {loaded} rows, the checkpoint {rows}")
        run.buffer.episode_starts = [int(s) for s in meta["episode_starts"]]
        # The environment: this episode's reset, then the exact MuJoCo state and time-limit count.
        run._reset()
        _set_mj_state(run.env, t["mj_state"].numpy())
        _time_limit(run.env)._elapsed_steps = meta["elapsed_steps"]
        run.obs = t["obs"].numpy().copy()
        current = np.asarray(run.env.unwrapped._get_obs(), np.float32)  # type: ignore[attr-defined]
        if not np.array_equal(current, run.obs):
            raise ValueError(f"{ckpt}: the restored MuJoCo state does not give the saved observation")
        return run, meta["extra"]


def _previous(ckpt_root: Path, name: str) -> str | None:
    older = sorted(p.name for p in ckpt_root.glob("step_*") if p.is_dir() and p.name < name)
    return older[-1] if older else None


def _buffer_chunks(buffer_dir: Path) -> list[tuple[int, int, Path]]:
    out = []
    for p in sorted(buffer_dir.glob("rows_*_*.npz")):
        _, a, b = p.stem.split("_")
        out.append((int(a), int(b), p))
    return out


def load_buffer(buffer_dir: Path, rows: int | None = None) -> dict[str, np.ndarray]:
    """The first ``rows`` rows (default: all) of a run's saved replay buffer."""
    parts = []
    for start, _stop, path in _buffer_chunks(buffer_dir):
        if rows is not None and start >= rows:
            break
        with np.load(path) as z:
            parts.append({k: z[k] for k in _BUFFER_FIELDS})
    data = {k: np.concatenate([p[k] for p in parts]) for k in _BUFFER_FIELDS}
    return {k: v[:rows] for k, v in data.items()} if rows is not None else data


def replay_record(run_dir: Path, rows: int) -> dict[str, np.ndarray]:
    """What rebuilds the first ``rows`` rows of a run's replay buffer: their actions, the row
    each episode starts at and its reset seed (the input of ``rebuild_replay``)."""
    ckpt_root = Path(run_dir) / "checkpoint"
    pointer = json.loads((ckpt_root / "latest.json").read_text())
    meta = json.loads((ckpt_root / pointer["dir"] / "meta.json").read_text())
    if rows <= 0 or rows > meta["buffer_rows"]:
        raise ValueError(f"rows: expected 1..{meta['buffer_rows']} (the run's buffer), got {rows}")
    starts = np.asarray([s for s in meta["episode_starts"] if s < rows], np.int64)
    seeds = np.asarray([episode_seed(meta["seed"], k) for k in range(len(starts))], np.uint64)
    actions = load_buffer(Path(run_dir) / "buffer", rows)["actions"]
    return {"actions": actions, "episode_starts": starts, "reset_seeds": seeds}


def rebuild_replay(
    env_id: str, actions: np.ndarray, episode_starts: np.ndarray, reset_seeds: np.ndarray
) -> dict[str, np.ndarray]:
    """Replay ``actions`` through MuJoCo: episode ``k`` starts at row ``episode_starts[k]`` from
    ``env.reset(seed=reset_seeds[k])``. Returns the buffer's fields plus ``timeouts``, the
    ``infos/qpos``/``infos/qvel`` of each observation and ``ended`` (the environment ended the
    episode there; a ``timeouts`` row that is not ``ended`` is the replay's end); raises if an
    episode ends elsewhere than where the next one starts (the actions belong to another
    environment or MuJoCo build)."""
    n = len(actions)
    env = make_env(env_id)
    u: Any = env.unwrapped  # a MujocoEnv: its model and data
    obs_dim = int(np.prod(env.observation_space.shape or (0,)))
    out = {
        "observations": np.zeros((n, obs_dim), np.float32),
        "actions": np.asarray(actions, np.float32),
        "rewards": np.zeros(n, np.float32),
        "terminals": np.zeros(n, bool),
        "timeouts": np.zeros(n, bool),
        "next_observations": np.zeros((n, obs_dim), np.float32),
        "infos/qpos": np.zeros((n, u.model.nq)),
        "infos/qvel": np.zeros((n, u.model.nv)),
        "ended": np.zeros(n, bool),
    }
    bounds = list(episode_starts) + [n]
    try:
        for k in range(len(episode_starts)):
            start, stop = int(bounds[k]), int(bounds[k + 1])
            obs, _ = env.reset(seed=int(reset_seeds[k]))
            for i in range(start, stop):
                out["observations"][i] = obs
                out["infos/qpos"][i] = u.data.qpos
                out["infos/qvel"][i] = u.data.qvel
                obs, reward, terminated, truncated, _ = env.step(out["actions"][i])
                out["rewards"][i] = reward
                out["terminals"][i] = terminated
                out["timeouts"][i] = truncated and not terminated
                out["next_observations"][i] = obs
                done = terminated or truncated
                out["ended"][i] = done
                if done != (i == stop - 1) and not (i == n - 1 and not done):
                    raise ValueError(f"actions: episode {k} ended at row {i}, the record says {stop - 1}")
    finally:
        env.close()
    if n and not (out["terminals"][-1] or out["timeouts"][-1]):
        out["timeouts"][-1] = True  # the replay's end cuts the last episode
    return out


def cpu_seconds() -> float:
    """CPU time of this process (all threads), the figure env-steps per CPU-second divide by."""
    return time.process_time()
