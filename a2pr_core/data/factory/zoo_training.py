"""Training the behaviour-policy zoo: SAC online, snapshots picked and shipped as safetensors actors.

Two trainers, the same algorithm and hyperparameters: ``lean`` (the default, ``train_lean``:
``lean_sac.LeanSAC``, a2pr's own torch pieces, deterministic and resumable bit for bit, its
whole replay buffer kept) and ``sb3`` (``train``: stable-baselines3's SAC, what the zoo was
first trained with). ``train`` runs stable-baselines3 SAC on one environment with one torch thread, saving every
``snapshot_every`` steps the actor's weights and a short deterministic evaluation into a work
directory, together with a resumable SB3 checkpoint (model and replay buffer). ``finalize``
picks the D4RL levels from the snapshots:

- ``expert``: the best snapshot (100-episode mean of the best few by the short evaluation);
- ``medium``: the snapshot before expert whose sampled return (with SAC's noise, as its dataset
  is collected) is closest to a third of expert's sampled return;
- the medium-replay chain: uniform random actions for SAC's warm-up, then every snapshot up
  to medium, each one standing for the ``snapshot_every`` steps of replay it collected;

and copies those actors with a ``manifest.json`` (returns, hashes, the command) into the
package (``a2pr_core/data/factory/zoo/<env>/``), which ``zoo`` reads; loading them needs neither
SB3 nor pickle.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np

from a2pr_core.data.factory import zoo
from a2pr_core.data.factory.collect import evaluate
from a2pr_core.data.factory.lean_sac import (
    LeanSAC,
    LeanSACConfig,
    replay_record,
)
from a2pr_core.data.factory.policies import SACPolicy, UniformPolicy, load_sac_actor
from a2pr_core.data.factory.zoo import (
    MANIFEST_VERSION,
    REPLAY_FILE,
    ZooPolicyMissing,
    check_env,
    sha256_file,
    train_command,
    write_json,
)
from a2pr_core.data.paths import atomic_path
from a2pr_core.envs.tasks import action_box, make_env
from a2pr_core.extras import require

logger = logging.getLogger(__name__)


# Expert returns the zoo is trained for (D4RL's expert level, over 100 deterministic episodes).
EXPERT_TARGETS = {"hopper": 3000.0, "walker2d": 4000.0, "halfcheetah": 9000.0}


# SB3 SAC hyperparameters (the library's defaults except the warm-up and buffer size).
SAC_HYPERPARAMETERS: dict[str, Any] = {
    "learning_rate": 3e-4,
    "buffer_size": 300_000,
    "learning_starts": 5_000,
    "batch_size": 256,
    "tau": 0.005,
    "gamma": 0.99,
    "train_freq": 1,
    "gradient_steps": 1,
}


def work_dir(env: str) -> Path:
    """Training state of ``env`` (``$A2PR_ZOO_WORK_DIR/<env>``, default ``~/.cache/a2pr/zoo-work``)."""
    root = os.environ.get("A2PR_ZOO_WORK_DIR") or os.path.join(os.path.expanduser("~"), ".cache", "a2pr", "zoo-work")
    return Path(root) / env


TRAINERS = ("lean", "sb3")


def lean_run_dir(env: str) -> Path:
    """Lean trainer's run of ``env`` (``$A2PR_ZOO_RUNS_DIR/<env>``, default ``~/.cache/a2pr/zoo-runs``)."""
    root = os.environ.get("A2PR_ZOO_RUNS_DIR") or os.path.join(os.path.expanduser("~"), ".cache", "a2pr", "zoo-runs")
    return Path(root) / env


def train_lean(
    env: str,
    *,
    steps: int = 1_000_000,
    resume: bool = False,
    seed: int = 0,
    snapshot_every: int = 5_000,
    eval_episodes: int = 10,
    progress: bool = True,
    command: str | None = None,
    run_dir: Path | None = None,
    config: LeanSACConfig | None = None,
    ship: bool = True,
    out_root: Path | None = None,
) -> Path:
    """Train lean SAC on ``env`` up to ``steps`` env steps; returns the run directory.

    Every ``snapshot_every`` steps: the actor (``snapshots/step_*.safetensors``), a deterministic
    ``eval_episodes``-episode evaluation, the training-episode returns and losses since the last
    snapshot (``evals.json``, the learning curve), and a full checkpoint (``checkpoint/``,
    ``buffer/``). With ``resume`` the run continues from its last checkpoint, exactly as if it
    had not stopped; without it, an existing run is an error (it is never overwritten). With
    ``ship`` the zoo is finalized into ``out_root`` (the package's zoo) at the end.
    """
    import torch

    torch.set_num_threads(1)
    env_id = check_env(env)
    if snapshot_every <= 0 or steps <= 0 or steps % snapshot_every:
        raise ValueError(f"steps: expected a positive multiple of snapshot_every={snapshot_every}, got {steps}")
    wd = Path(run_dir) if run_dir is not None else lean_run_dir(env)
    wd.mkdir(parents=True, exist_ok=True)
    lock = _lock_run(wd)
    try:
        return _train_lean_locked(
            env,
            env_id,
            wd,
            steps=steps,
            resume=resume,
            seed=seed,
            snapshot_every=snapshot_every,
            eval_episodes=eval_episodes,
            progress=progress,
            command=command,
            config=config,
            ship=ship,
            out_root=out_root,
        )
    finally:
        lock.close()


def _lock_run(wd: Path) -> Any:
    """An exclusive lock on the run directory (released when the process ends, however it ends)."""
    import fcntl

    fh = open(wd / "run.lock", "a")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.close()
        raise ValueError(f"run_dir: another process is training the run in {wd}") from None
    return fh


def _train_lean_locked(
    env: str,
    env_id: str,
    wd: Path,
    *,
    steps: int,
    resume: bool,
    seed: int,
    snapshot_every: int,
    eval_episodes: int,
    progress: bool,
    command: str | None,
    config: LeanSACConfig | None,
    ship: bool,
    out_root: Path | None,
) -> Path:
    from safetensors.torch import save_file
    from tqdm import tqdm

    ckpt_root, buffer_dir, snap_dir = wd / "checkpoint", wd / "buffer", wd / "snapshots"
    evals_path = wd / "evals.json"
    if (ckpt_root / "latest.json").exists():
        if not resume:
            raise ValueError(f"run_dir: {wd} holds a run already; pass --resume to continue it or choose another --out")
        run, _ = LeanSAC.load(ckpt_root, buffer_dir)
        state = json.loads(evals_path.read_text())
        if run.env_id != env_id:
            raise ValueError(f"env: the run in {wd} is {run.env_id}, not {env_id}")
        if state["snapshot_every"] != snapshot_every:
            raise ValueError(
                f"snapshot_every: the run in {wd} snapshots every {state['snapshot_every']}, got {snapshot_every}"
            )
        state["snapshots"] = [s for s in state["snapshots"] if s["step"] <= run.step]
        logger.info("resuming %s from step %d (%s)", env, run.step, wd)
    else:
        config = config or LeanSACConfig()
        run = LeanSAC(env_id, config, seed)
        state = {
            "env": env,
            "env_id": env_id,
            "trainer": "lean",
            "seed": seed,
            "snapshot_every": snapshot_every,
            "hyperparameters": config.to_json(),
            "snapshots": [],
            "train_seconds": 0.0,
            "cpu_seconds": 0.0,
            "commands": [],
        }
    state["commands"].append(command or f"{train_command(env)} --steps {steps}")
    snap_dir.mkdir(parents=True, exist_ok=True)
    bar = tqdm(total=steps, initial=run.step, desc=f"zoo {env}", unit="step", disable=not progress)
    clock = {"wall": time.monotonic(), "cpu": time.process_time(), "episodes": len(run.episode_returns)}

    def on_step(r: LeanSAC) -> None:
        bar.update(1)
        if r.step % snapshot_every:
            return
        name = _snapshot_name(r.step)
        policy = r.policy()
        with atomic_path(snap_dir / name) as tmp:
            save_file({k: v.contiguous() for k, v in policy.actor.state_dict().items()}, str(tmp))
        eval_cpu = time.process_time()
        returns = evaluate(lambda: make_env(env_id), policy, eval_episodes, seed=10_000 + r.step)
        now_wall, now_cpu = time.monotonic(), time.process_time()
        train_returns = [ret for _, ret in r.episode_returns[int(clock["episodes"]) :]]
        state["train_seconds"] = float(state["train_seconds"]) + now_wall - clock["wall"]
        state["cpu_seconds"] = float(state["cpu_seconds"]) + now_cpu - clock["cpu"]
        entry = {
            "step": r.step,
            "file": name,
            "eval_episodes": eval_episodes,
            "return_mean": float(returns.mean()),
            "return_std": float(returns.std()),
            "train_episodes": len(train_returns),
            "train_return_mean": float(np.mean(train_returns)) if train_returns else None,
            "eval_cpu_seconds": round(now_cpu - eval_cpu, 2),
            "wall_seconds": round(state["train_seconds"], 1),
            "cpu_seconds": round(state["cpu_seconds"], 1),
            **{k: round(v, 5) for k, v in r.read_stats().items()},
        }
        window = now_cpu - clock["cpu"]
        entry["steps_per_cpu_second"] = round(snapshot_every / window, 1) if window > 0 else None
        state["snapshots"] = [s for s in state["snapshots"] if s["step"] != r.step] + [entry]
        state["trained_steps"] = r.step
        # The curve first: a crash before the checkpoint lands leaves an entry past the checkpoint,
        # which a resume drops and redoes (the other order would lose the entry for good).
        write_json(evals_path, state)
        r.save(ckpt_root, buffer_dir)
        clock.update(wall=time.monotonic(), cpu=time.process_time(), episodes=len(r.episode_returns))
        bar.set_postfix(ret=f"{entry['return_mean']:.0f}")
        logger.info(
            "%s step %d: eval return %.1f +- %.1f, train return %s over %d episodes, "
            "%.1f steps/cpu-s, %.0f cpu-s so far",
            env,
            r.step,
            entry["return_mean"],
            entry["return_std"],
            entry["train_return_mean"],
            len(train_returns),
            entry["steps_per_cpu_second"] or 0.0,
            state["cpu_seconds"],
        )

    try:
        run.run(steps, on_step)
    finally:
        bar.close()
        run.env.close()
    if ship:
        finalize(env, run_dir=wd, out_root=out_root)
    return wd


def _snapshot_name(step: int) -> str:
    return f"step_{step:07d}.safetensors"


def _sb3_actor_policy(model: Any, env_id: str) -> SACPolicy:
    """The SB3 model's current actor as an a2pr batched policy (a copy of its weights)."""
    from a2pr_core.data.factory.policies import SACActor

    state = {k: v.detach().cpu().clone() for k, v in model.actor.state_dict().items()}
    hidden = tuple(int(state[k].shape[0]) for k in sorted(state) if k.startswith("latent_pi") and k.endswith("weight"))
    actor = SACActor(int(state["latent_pi.0.weight"].shape[1]), int(state["mu.weight"].shape[0]), hidden)
    actor.load_state_dict(state)
    actor.eval()
    space = model.action_space
    return SACPolicy(actor, np.asarray(space.low, np.float64), np.asarray(space.high, np.float64))


def train(
    env: str,
    *,
    steps: int = 150_000,
    resume: bool = False,
    seed: int = 0,
    snapshot_every: int = 5_000,
    eval_episodes: int = 10,
    progress: bool = True,
    command: str | None = None,
    out_root: Path | None = None,
) -> Path:
    """Train SAC on ``env`` for ``steps`` env steps in total, then ``finalize``; returns the zoo dir.

    With ``resume`` an interrupted (or shorter) run continues from its last checkpoint.
    ``out_root`` replaces the package's zoo directory (tests, experiments).
    """
    require("zoo", "training a behavior policy")
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm import tqdm

    torch.set_num_threads(1)
    env_id = check_env(env)
    if steps <= 0 or steps % snapshot_every:
        raise ValueError(f"steps: expected a positive multiple of {snapshot_every}, got {steps}")
    wd = work_dir(env)
    snap_dir = wd / "snapshots"
    snap_dir.mkdir(parents=True, exist_ok=True)
    evals_path = wd / "evals.json"
    model_path = wd / "model.zip"
    buffer_path = wd / "replay_buffer.pkl"
    gym_env = make_env(env_id)

    state: dict = {
        "env": env,
        "env_id": env_id,
        "seed": seed,
        "snapshot_every": snapshot_every,
        "hyperparameters": SAC_HYPERPARAMETERS,
        "snapshots": [],
        "train_seconds": 0.0,
        "commands": [],
    }
    if resume and model_path.exists() and evals_path.exists():
        model = SAC.load(model_path, env=gym_env, device="cpu")
        model.load_replay_buffer(buffer_path)
        state = json.loads(evals_path.read_text())
        state["snapshots"] = [s for s in state["snapshots"] if s["step"] <= model.num_timesteps]
        logger.info("resuming %s from step %d", env, model.num_timesteps)
    else:
        if model_path.exists() and not resume:
            logger.info("starting %s from scratch (pass --resume to continue the saved run)", env)
        model = SAC("MlpPolicy", gym_env, seed=seed, device="cpu", verbose=0, **SAC_HYPERPARAMETERS)
    state["commands"].append(command or f"{train_command(env)} --steps {steps}")
    start_step = int(model.num_timesteps)

    class _Snapshots(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.bar = tqdm(total=steps, initial=start_step, desc=f"zoo {env}", unit="step", disable=not progress)
            self.t0 = time.monotonic()
            self.seconds0 = float(state["train_seconds"])

        def _on_step(self) -> bool:
            self.bar.update(1)
            step = int(self.num_timesteps)
            if step % snapshot_every:
                return True
            from safetensors.torch import save_file

            policy = _sb3_actor_policy(self.model, env_id)
            name = _snapshot_name(step)
            with atomic_path(snap_dir / name) as tmp:
                save_file({k: v.contiguous() for k, v in policy.actor.state_dict().items()}, str(tmp))
            returns = evaluate(lambda: make_env(env_id), policy, eval_episodes, seed=10_000 + step)
            entry = {
                "step": step,
                "file": name,
                "eval_episodes": eval_episodes,
                "return_mean": float(returns.mean()),
                "return_std": float(returns.std()),
            }
            state["snapshots"] = [s for s in state["snapshots"] if s["step"] != step] + [entry]
            self.bar.set_postfix(ret=f"{entry['return_mean']:.0f}")
            self.model.save(model_path)
            model.save_replay_buffer(buffer_path)  # the SAC this callback was made for
            state["train_seconds"] = self.seconds0 + time.monotonic() - self.t0
            state["trained_steps"] = step
            write_json(evals_path, state)
            logger.info("%s step %d: return %.1f +- %.1f", env, step, entry["return_mean"], entry["return_std"])
            return True

    remaining = steps - start_step
    if remaining > 0:
        callback = _Snapshots()
        try:
            model.learn(total_timesteps=remaining, callback=callback, reset_num_timesteps=False)
        finally:
            callback.bar.close()
    gym_env.close()
    return finalize(env, out_root=out_root, run_dir=wd)


@dataclass(frozen=True)
class _Scored:
    step: int
    file: str
    mean: float
    std: float


def _eval100(env_id: str, weights: Path, step: int, episodes: int, *, sampled: bool = False) -> _Scored:
    """Returns of the snapshot's deterministic actor (tanh of the mean), or ``sampled``: with
    SAC's own exploration noise, as the datasets are collected."""
    actor = load_sac_actor(weights)
    space = action_box(env_id)
    low, high = np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)
    policy = SACPolicy(actor, low, high, stochastic=sampled)
    returns = evaluate(lambda: make_env(env_id), policy, episodes, seed=(40_000 if sampled else 20_000) + step)
    return _Scored(step, weights.name, float(returns.mean()), float(returns.std()))


#: Episodes per snapshot when screening every snapshot before expert for medium.
MEDIUM_SCREEN_EPISODES = 10


def default_run_dir(env: str) -> Path:
    """The run ``finalize`` reads by default: the lean trainer's if it has one, else SB3's."""
    lean = lean_run_dir(env)
    return lean if (lean / "evals.json").exists() else work_dir(env)


def finalize(
    env: str, *, episodes: int = 100, candidates: int = 3, out_root: Path | None = None, run_dir: Path | None = None
) -> Path:
    """Pick expert, medium and the medium-replay chain from the run's snapshots; ship them."""
    import torch

    torch.set_num_threads(1)
    env_id = check_env(env)
    wd = Path(run_dir) if run_dir is not None else default_run_dir(env)
    state = json.loads((wd / "evals.json").read_text())
    snaps = sorted(state["snapshots"], key=lambda s: s["step"])
    if not snaps:
        raise ZooPolicyMissing(f"{env}: the run in {wd} has no snapshot yet; run `{train_command(env)}`")
    snap_dir = wd / "snapshots"

    best = sorted(snaps, key=lambda s: -s["return_mean"])[:candidates]
    scored = [_eval100(env_id, snap_dir / s["file"], s["step"], episodes) for s in best]
    expert = max(scored, key=lambda s: s.mean)  # the deterministic actor: the targets' protocol
    # Medium is the snapshot whose *dataset* sits at a third of the expert's: both datasets
    # sample SAC's noise, and a snapshot of an unstable stretch can return far more (or less)
    # with the noise than without (hopper: 1056 deterministic, 2332 sampled at 275k steps).
    expert_sampled = _eval100(env_id, snap_dir / expert.file, expert.step, episodes, sampled=True)
    target = expert_sampled.mean / 3.0
    before = [s for s in snaps if s["step"] < expert.step] or snaps
    screen = [
        _eval100(env_id, snap_dir / s["file"], s["step"], min(episodes, MEDIUM_SCREEN_EPISODES), sampled=True)
        for s in before
    ]
    near = sorted(screen, key=lambda s: abs(s.mean - target))[:candidates]
    scored_medium = [_eval100(env_id, snap_dir / s.file, s.step, episodes, sampled=True) for s in near]
    medium_sampled = min(scored_medium, key=lambda s: abs(s.mean - target))
    medium = _eval100(env_id, snap_dir / medium_sampled.file, medium_sampled.step, episodes)
    lean = state.get("trainer") == "lean"
    # SB3's run keeps no whole replay: medium-replay is rebuilt from the snapshots up to medium.
    chain = [] if lean else [s for s in snaps if s["step"] <= medium.step]

    out = (out_root or zoo.ZOO_ROOT) / env  # the module's: tests point it elsewhere
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    shipped = {s["file"] for s in chain} | {expert.file, medium.file}
    for name in sorted(shipped):
        shutil.copyfile(snap_dir / name, out / name)
    replay: dict | None = None
    if lean:
        # The literal replay buffer up to medium, as the actions and reset seeds that rebuild it.
        record = replay_record(wd, medium.step)
        with atomic_path(out / REPLAY_FILE) as tmp, open(tmp, "wb") as fh:
            np.savez_compressed(fh, **cast(dict[str, Any], record))  # str -> Any: numpy types its own keywords
        shipped.add(REPLAY_FILE)
        replay = {
            "file": REPLAY_FILE,
            "rows": int(medium.step),
            "episodes": len(record["episode_starts"]),
            "note": "the run's replay buffer up to the medium snapshot (its first `rows` env steps): "
            "actions, episode start rows and reset seeds; lean_sac.rebuild_replay replays "
            "them through MuJoCo",
        }
    # Random-policy reference on the same evaluation protocol.
    space = action_box(env_id)
    random_returns = evaluate(
        lambda: make_env(env_id),
        UniformPolicy(np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)),
        episodes,
        seed=30_000,
    )
    if state.get("trainer") == "lean":
        algo = "SAC (a2pr lean_sac: SB3's algorithm and defaults on a2pr's torch pieces), 1 torch thread"
    else:
        import stable_baselines3

        algo = f"SAC (stable-baselines3 {stable_baselines3.__version__}), 1 torch thread"
    manifest = {
        "manifest_version": MANIFEST_VERSION,
        "env": env,
        "env_id": env_id,
        "algo": algo,
        "trainer": state.get("trainer", "sb3"),
        "hyperparameters": state["hyperparameters"],
        "seed": state["seed"],
        "trained_steps": max(s["step"] for s in snaps),
        "train_seconds": round(float(state["train_seconds"]), 1),
        "cpu_seconds": round(float(state["cpu_seconds"]), 1) if "cpu_seconds" in state else None,
        "snapshot_every": state["snapshot_every"],
        "commands": state["commands"],
        "evaluation": f"deterministic actor (tanh of the mean), {episodes} episodes; "
        f"snapshots: {snaps[0]['eval_episodes']} episodes; expert and medium picked "
        f"among {candidates} re-evaluated candidates each",
        "random": {
            "return_mean": float(random_returns.mean()),
            "return_std": float(random_returns.std()),
            "episodes": episodes,
        },
        "expert": {
            "step": expert.step,
            "file": expert.file,
            "return_mean": expert.mean,
            "return_std": expert.std,
            "sampled_return_mean": expert_sampled.mean,
            "sampled_return_std": expert_sampled.std,
            "episodes": episodes,
        },
        "medium": {
            "step": medium.step,
            "file": medium.file,
            "return_mean": medium.mean,
            "return_std": medium.std,
            "sampled_return_mean": medium_sampled.mean,
            "sampled_return_std": medium_sampled.std,
            "episodes": episodes,
            "target": target,
            "picked_by": f"sampled return (SAC's noise, as its dataset) closest to a third of the expert's "
            f"sampled return: every snapshot before expert over {min(episodes, MEDIUM_SCREEN_EPISODES)} "
            f"episodes, the {candidates} closest over {episodes}",
        },
        "snapshots": snaps,
        "sha256": {name: sha256_file(out / name) for name in sorted(shipped)},
    }
    if replay is not None:
        manifest["medium_replay"] = replay
    else:
        manifest["medium_replay_chain"] = {
            "warmup_steps": int(state["hyperparameters"]["learning_starts"]),
            "files": [s["file"] for s in chain],
            "note": "uniform random actions for the warm-up, then each snapshot for the "
            "snapshot_every steps that followed it, sampled with SAC's exploration noise",
        }
    write_json(out / "manifest.json", manifest)
    logger.info(
        "%s: expert step %d return %.1f; medium step %d return %.1f",
        env,
        expert.step,
        expert.mean,
        medium.step,
        medium.mean,
    )
    return out
