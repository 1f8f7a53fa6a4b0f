"""Learned adversaries: TD3 trained to perturb a saved policy's features (SA-RL or PA-AD).

    python recipes/study/train_adversary.py results/study/cat_seed0 results/study/joint_l2loss_seed0
    python recipes/study/train_adversary.py RUN --parametrisation perturbation --frames 200000
    python recipes/study/train_adversary.py RUN --seed 1    # a second adversary seed
    python recipes/study/train_adversary.py RUN --warm-start best-push --keep best

For every run: an adversary (``frm_recipes.adversary``) trained on the training scenes in both
traffic modes against the run's frozen policy, its learning curve (CAT's protocol on the test
scenes every ``--eval-interval`` frames) and a final measurement with the evaluation PGD, in
``<run>/adversaries/<parametrisation>_<reward>_eps<eps>_seed<seed>/`` (``record.json``,
``adversary.pt``). ``--warm-start`` starts a PA-AD adversary from a fixed push (``best-push``:
the run's strongest by failure rate in its ``audit.json``, or an angle such as ``180deg``),
for adversaries that end weaker than the push. A finished adversary is skipped;
``--remeasure`` measures its final evaluation again instead (after the episode summary gained a
metric).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import torch

from frm_recipes.adversary import adversary_dir, best_push, remeasure_final, train_run_adversary
from frm_recipes.cli import ArgumentParser, check_run_folders
from torchrl_frm.attacks.learned import ADVERSARY_REWARDS, PARAMETRISATIONS
from torchrl_frm.attacks.trainer import KEEP, AdversarySettings
from torchrl_frm.audit import push_directions

BEST_PUSH = "best-push"


def main(argv: list[str] | None = None) -> None:
    """Parse the command line and train one adversary per run."""
    defaults = AdversarySettings()
    parser = ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dirs", nargs="+", type=Path)
    parser.add_argument(
        "--parametrisation", default=defaults.parametrisation, choices=PARAMETRISATIONS
    )
    parser.add_argument("--reward", default=defaults.reward, choices=ADVERSARY_REWARDS)
    parser.add_argument("--eps", type=float, default=defaults.eps)
    parser.add_argument("--frames", type=int, default=defaults.frames)
    parser.add_argument("--num-envs", type=int, default=defaults.num_envs)
    parser.add_argument("--eval-interval", type=int, default=defaults.eval_interval)
    parser.add_argument("--eval-scenes", type=int, default=defaults.eval_scenes)
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument(
        "--keep",
        default=defaults.keep,
        choices=KEEP,
        help="the weights it keeps: the last, or the best point of its learning curve",
    )
    parser.add_argument(
        "--exploration-noise",
        type=float,
        default=defaults.exploration_noise,
        help="std of the Gaussian noise on its action (its folder name says a non-default one)",
    )
    parser.add_argument(
        "--warm-start",
        choices=[BEST_PUSH, *push_directions()],
        help="start from a fixed push: the run's strongest (best-push) or one angle",
    )
    parser.add_argument("--remeasure", action="store_true", help="re-measure finished ones")
    parser.add_argument(
        "--threads", type=int, default=1, help="torch CPU threads (1: side by side)"
    )
    args = parser.parse_args(argv)
    try:
        settings = AdversarySettings(
            parametrisation=args.parametrisation,
            reward=args.reward,
            eps=args.eps,
            frames=args.frames,
            num_envs=args.num_envs,
            eval_interval=args.eval_interval,
            eval_scenes=args.eval_scenes,
            seed=args.seed,
            exploration_noise=args.exploration_noise,
            keep=args.keep,
        )
    except ValueError as error:
        parser.error(str(error))
    check_run_folders(parser, args.run_dirs)
    if args.warm_start is not None and settings.parametrisation != "direction":
        parser.error("--warm-start needs --parametrisation direction")
    starts = {}
    for run in args.run_dirs:
        try:
            angle = best_push(run)[0] if args.warm_start == BEST_PUSH else args.warm_start
        except ValueError as error:
            parser.error(str(error))
        starts[run] = None if angle is None else tuple(push_directions()[angle])
    torch.set_num_threads(args.threads)
    for run in args.run_dirs:
        settings = replace(settings, warm_start=starts[run])
        if args.remeasure:
            record = remeasure_final(run, settings)
        else:
            record = train_run_adversary(run, settings)
        final = record["final"]
        print(
            f"{adversary_dir(run, settings)}: failure {final['normal/failure_rate']:.2f} / "
            f"{final['adversarial/failure_rate']:.2f} (normal / adversarial traffic), "
            f"trained in {record['train_s'] / 60:.1f} min"
        )


if __name__ == "__main__":
    main()
