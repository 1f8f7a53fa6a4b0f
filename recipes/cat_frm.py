"""CAT + FRM: TD3 (or SAC) with feature-space robustness, trained in CAT's adversarial traffic.

    python recipes/cat_frm.py                                  # the defaults of config.yaml
    python recipes/cat_frm.py loss.variant=critic loss.eps=0.02 seed=3
    python recipes/cat_frm.py profile=driver seed=1            # a profile (recipes/profile/)
    python recipes/cat_frm.py -m loss.eps=0.02,0.1 seed=0,1    # a small local grid, one by one
    python recipes/cat_frm.py --help                           # the configuration; --cfg job

The command line is Hydra's (as TorchRL's sota-implementations); Hydra writes nothing itself.

Writes ``runs/<name>/``: ``record.json`` (config, metrics over time, final metrics), a checkpoint
(a killed run restarted with the same command resumes from it), ``policy.pt`` (the actor that
``eval.policy`` names), ``critic.pt`` (the Q ensemble's parameters) and, unless
``logger.backend=none``, an offline W&B run (online when W&B is configured; ``WANDB_MODE`` wins).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl._utils import timeit
from torchrl.envs.utils import RandomPolicy
from tqdm.auto import tqdm

from frm_recipes.adversarial_training import (
    ADDED_KEYS,
    TRAINING_ADVERSARY,
    AdversaryLearner,
    attacked_env,
)
from frm_recipes.config import (
    CONFIG_DIR,
    adversary_training_on,
    checked_config,
    grid_points,
    load_config,
    resolve_device,
)
from frm_recipes.factories import (
    eval_scenarios,
    make_collector,
    make_env,
    make_eval_env,
    make_exploration_policy,
    make_logger,
    make_loss,
    make_networks,
    make_optimizers,
    make_replay_buffer,
)
from frm_recipes.runs import (
    CHECKPOINT,
    CRITIC,
    POLICY,
    RECORD,
    RunRecord,
    final_metrics,
    load_training_state,
    make_run_dir,
    save_final_networks,
    save_training_state,
)
from frm_recipes.schedules import (
    adversary_probability_at,
    eps_at,
    lr_at,
    set_lr,
    step_size_at,
    training_phase,
)
from frm_recipes.transitions import make_n_step, timeout_as_terminal
from frm_recipes.update import NonFiniteError, NonFiniteGuard, make_update_step
from torchrl_frm.envs import IDMLaneKeeper, cat_evaluation
from torchrl_frm.envs.observation import OBSERVATION_LAYOUT
from torchrl_frm.metrics import gradient_profile, robustness_metrics
from torchrl_frm.update import timed


def evaluate(cfg: dict, eval_env, actor, loss) -> dict[str, float]:
    """CAT's normal-then-adversarial protocol on the test scenes, and Table II's metrics.

    ``eval/*``: the online actor; TD3 also logs ``eval_target/*``, its target (Polyak-averaged)
    actor. The robustness metrics are measured on states the online actor visits in the test
    scenes; ``grad/<block>`` is the critic's mean ``|dQ/df|`` over each observation block there
    (``grad/dead_features``: how many features are below 0.05).
    """
    scenarios = eval_scenarios(cfg)
    online = cat_evaluation(eval_env, actor, scenarios).summary()
    metrics = {f"eval/{k}": v for k, v in online.items()}
    if cfg["loss"]["algorithm"] == "td3":
        with loss.target_actor_network_params.to_module(actor):
            target = cat_evaluation(eval_env, actor, scenarios).summary()
        metrics.update({f"eval_target/{k}": v for k, v in target.items()})
    width = max(1, eval_env.batch_size.numel())
    steps = max(1, -(-cfg["eval"]["robustness_batch"] // width))
    with torch.no_grad():
        states = eval_env.rollout(steps, actor, break_when_any_done=False).reshape(-1)
    states = states[: cfg["eval"]["robustness_batch"]]
    robust = robustness_metrics(loss, states, eps=cfg["eval"]["robustness_eps"])
    metrics.update({f"robust/{k}": v for k, v in robust.items() if isinstance(v, float)})
    profile = gradient_profile(loss, states, OBSERVATION_LAYOUT)
    metrics.update({f"grad/{name}": value for name, value in profile["blocks"].items()})
    metrics["grad/dead_features"] = float(profile["dead_features"])
    metrics["grad/l1_over_l2"] = profile["l1_over_l2"]
    return metrics


def main(argv: list[str] | None = None) -> Path:
    """Train from ``key=value`` overrides (or resume, or skip a finished run): the run folder.

    ``ValueError`` for bad input, before anything starts.
    """
    return train(load_config(sys.argv[1:] if argv is None else argv))


def train(cfg: dict) -> Path:
    """Train with a checked config (``frm_recipes.config.load_config``); returns the run folder."""
    if cfg["threads"] is not None:
        torch.set_num_threads(cfg["threads"])
    device = resolve_device(cfg["env"]["device"])
    run_dir = make_run_dir(cfg)
    record = RunRecord(run_dir / RECORD, cfg)
    if record.finished:
        print(f"already finished: {run_dir}")
        return run_dir
    timeit.erase()
    torch.manual_seed(cfg["seed"])
    np.random.seed(cfg["seed"])
    env, eval_env = make_env(cfg, device), make_eval_env(cfg, device)
    env.set_seed(cfg["seed"])
    actor, qvalue = make_networks(cfg, env, device)
    loss, updater = make_loss(cfg, actor, qvalue, env, device)
    optimizers = make_optimizers(cfg, loss)
    buffer, n_step = make_replay_buffer(cfg, device), make_n_step(cfg)
    learner = (
        AdversaryLearner(cfg, loss, env.batch_size.numel(), device)
        if adversary_training_on(cfg)
        else None
    )
    frames = updates = 0
    wall_before = 0.0  # loop seconds of earlier segments, up to their last checkpoint
    checkpoint = run_dir / CHECKPOINT
    if checkpoint.exists():
        counters = load_training_state(
            checkpoint, device, loss, buffer, optimizers, env, adversary=learner
        )
        frames, updates, wall_before = counters["frames"], counters["updates"], counters["wall_s"]
        print(f"resuming {run_dir} at {frames} frames")
    record.rewind(frames)
    record.start_segment(frames)
    logger = make_logger(cfg, run_dir)
    baselines = {"random": RandomPolicy(eval_env.action_spec), "idm": IDMLaneKeeper().as_policy()}
    for name, policy in baselines.items():  # the reference lines of recipes/plot.py
        if name not in record.data["baselines"]:
            with timed("eval", device):
                record.data["baselines"][name] = cat_evaluation(
                    eval_env, policy, eval_scenarios(cfg)
                ).summary()
            record.save()

    col, interval = cfg["collector"], cfg["eval"]["interval_frames"]
    ckpt_interval = cfg["output"]["checkpoint_interval_frames"]
    next_eval, next_ckpt = (
        (frames // interval + 1) * interval,
        (frames // ckpt_interval + 1) * ckpt_interval,
    )
    env.set_adversarial_probability(adversary_probability_at(cfg, frames))
    collector = make_collector(
        cfg,
        attacked_env(env, learner),
        make_exploration_policy(cfg, actor, env, device),
        frames,
        device,
    )
    step, guard = make_update_step(cfg, loss, optimizers, updater), NonFiniteGuard()
    bar = tqdm(
        total=col["total_frames"], initial=frames, desc=run_dir.name, unit="frame", mininterval=2.0
    )
    start, start_frames, latest = time.perf_counter(), frames, {}
    saved_frames = frames if checkpoint.exists() else None

    def save(final: bool = False) -> None:
        counters = {
            "frames": frames,
            "updates": updates,
            "wall_s": wall_before + time.perf_counter() - start,
        }
        save_training_state(checkpoint, counters, loss, buffer, optimizers, env, learner)
        if final:
            save_final_networks(run_dir, cfg, actor, loss)
            if learner is not None:
                torch.save(learner.actor.state_dict(), run_dir / TRAINING_ADVERSARY)

    batches = iter(collector)
    try:
        while True:
            with timed("collect", device):
                batch = next(batches, None)
            if batch is None:
                break
            phase = training_phase(cfg, frames)  # who learns from this batch
            frames += batch.numel()
            guard.check_batch(batch, frames)
            with timed("buffer/extend", device):
                if cfg["env"]["timeout_terminal"]:
                    batch = timeout_as_terminal(batch)
                if learner is not None:
                    learner.observe(batch, phase)
                    if frames > col["init_random_frames"]:  # once the victim acts itself
                        learner.extend(batch)
                    batch = batch.exclude(*ADDED_KEYS, *(("next", key) for key in ADDED_KEYS))
                stored = batch if n_step is None else n_step.transitions(batch)
                if stored is not None:  # n-step: nothing until n_steps + 1 frames per env
                    buffer.extend(stored.reshape(-1))
            if frames < col["total_frames"]:  # the collector closes its env after the last batch
                env.set_adversarial_probability(adversary_probability_at(cfg, frames))
            loss.eps = eps_at(cfg, frames)
            loss.step_size = step_size_at(cfg, loss.eps)
            set_lr(optimizers, lr_at(cfg, frames))
            if learner is not None and phase != "victim":
                with timed("adversary/update", device):
                    latest.update({f"adversary/{k}": v for k, v in learner.update().items()})
            if frames >= col["init_random_frames"] and phase != "adversary":
                for _ in range(cfg["optim"]["updates_per_batch"]):
                    updates += 1
                    with timed("buffer/sample", device):
                        sample = buffer.sample().to(device)
                    metrics = step(sample, updates)
                    guard.watch(metrics, updates)
                    latest.update(metrics)
                guard.check(frames)  # the one host read of the batch's updates
            if frames >= next_eval or frames >= col["total_frames"]:
                with timed("eval", device):
                    metrics = evaluate(cfg, eval_env, actor, loss)
                with timed("logging", device):
                    metrics.update({f"train/{k}": float(v) for k, v in latest.items()})
                    metrics.update(
                        {
                            "train/adversarial_probability": adversary_probability_at(cfg, frames),
                            "train/eps": eps_at(cfg, frames),
                            "train/lr": lr_at(cfg, frames),
                            "train/updates": updates,
                            **(
                                {}
                                if learner is None
                                else {
                                    "adversary/updates": learner.updates,
                                    **{
                                        f"adversary/{k}": v
                                        for k, v in learner.episode_rates().items()
                                    },
                                }
                            ),
                            **timeit.todict(percall=False, prefix="time"),
                        }
                    )
                    record.log(frames, metrics)
                    if logger is not None:
                        for key, value in metrics.items():
                            logger.log_scalar(key, value, step=frames)
                next_eval += interval
                bar.set_postfix(
                    fps=f"{(frames - start_frames) / (time.perf_counter() - start):.0f}",
                    completion=f"{metrics['eval/normal/route_completion']:.2f}",
                    crash_adv=f"{metrics['eval/adversarial/crash_rate']:.2f}",
                )
            if frames >= next_ckpt:
                with timed("checkpoint", device):
                    save()
                saved_frames, next_ckpt = frames, next_ckpt + ckpt_interval
            bar.update(batch.numel())
    except NonFiniteError as error:
        kept = (
            f"the last good checkpoint ({saved_frames} frames) is kept: {checkpoint}"
            if saved_frames is not None
            else "no checkpoint had been written"
        )
        message = f"{error}; training stopped, {kept}"
        record.data["stopped"] = message
        record.save()
        raise NonFiniteError(message) from None
    finally:
        collector.shutdown()
        bar.close()
    with timed("checkpoint", device):
        save(final=True)
    record.data["final"] = final_metrics(cfg, record.data["history"], frames, updates)
    if learner is not None:
        record.data["adversary_training"] = learner.summary()
    record.data["wall_s"] = wall_before + time.perf_counter() - start
    record.data["finished"] = True
    record.save()
    if logger is not None:
        import wandb

        wandb.finish()
    final, random = record.data["final"], record.data["baselines"]["random"]

    def pair(source: dict, metric: str) -> str:
        return f"{source[f'normal/{metric}']:.3f} / {source[f'adversarial/{metric}']:.3f}"

    print(
        f"done: {frames} frames, {updates} updates in {record.data['wall_s'] / 60:.1f} min. "
        f"Test scenes, normal / adversarial traffic, {cfg['eval']['policy']} actor, mean of the "
        f"last {final['window']} evaluations:"
    )
    for metric in ("crash_rate", "route_completion"):
        print(
            f"  {metric:<17} {pair(final, metric)} (last evaluation: "
            f"{pair(final['last'], metric)}; random policy: {pair(random, metric)})"
        )
    print(f"results:     {run_dir} ({RECORD}: metrics; {POLICY}: actor; {CRITIC}: critic)")
    print(f"re-evaluate: python recipes/evaluate.py {run_dir}")
    print(f"plot curves: python recipes/plot.py {run_dir} --out {run_dir / 'curves.png'}")
    return run_dir


@hydra.main(config_path=str(CONFIG_DIR), config_name="config", version_base="1.3")
def hydra_main(cfg: DictConfig) -> None:
    """The command line: one run, or one per point of a ``-m`` grid."""
    try:
        train(checked_config(OmegaConf.to_container(cfg, resolve=True)))
    except NonFiniteError as error:
        sys.exit(f"error: {error}")


HYDRA_INFO_FLAGS = ("--help", "-h", "--hydra-help", "--cfg", "-c", "--info", "-i", "--version")
"""Flags after which Hydra prints and exits: nothing to check."""


def check_command_line(args: list[str]) -> None:
    """Exit with status 2 and one line for bad input, before Hydra starts anything.

    Every point of a ``-m`` grid is checked, and its output folder must be writable.
    """
    if any(arg.partition("=")[0] in HYDRA_INFO_FLAGS for arg in args):
        return
    multirun = any(arg in ("-m", "--multirun") for arg in args)
    overrides = [arg for arg in args if arg not in ("-m", "--multirun")]
    try:
        configs = [
            load_config(point) for point in (grid_points(overrides) if multirun else [overrides])
        ]
        for cfg in configs:  # only when every point is valid: a run folder is a start
            make_run_dir(cfg)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    check_command_line(sys.argv[1:])
    hydra_main()
