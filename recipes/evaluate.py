"""Re-evaluate a saved policy with CAT's protocol (normal pass, then adversarial pass).

    python recipes/evaluate.py runs/<name>                      # the run's own test scenes
    python recipes/evaluate.py runs/<name> --bank-seed 1        # an unseen scene bank
    python recipes/evaluate.py runs/<name> --json               # one JSON object
    python recipes/evaluate.py runs/<name> --backend metadrive  # on MetaDrive (the extra)
    python recipes/evaluate.py idm --attribution                # the scripted IDM keeper

``RUN_DIR`` is a recipe run folder (``record.json`` + ``policy.pt``; the policy is the actor that
``eval.policy`` saved, so evaluating with the run's own bank reproduces its last evaluation), or
``idm`` for the scripted IDM lane keeper. The JSON keys are those of ``record.json``'s final
metrics: ``normal/crash_rate``, ``adversarial/route_completion``, ...; with ``--attribution``
also ``<pass>/crashes/<kind>`` (see :func:`torchrl_frm.envs.attribution.crash_attribution`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from frm_recipes.cli import ArgumentParser
from frm_recipes.config import load_config
from frm_recipes.factories import eval_scenarios, make_eval_env
from frm_recipes.runs import POLICY, RECORD, load_networks, missing_files, saved_config
from torchrl_frm.envs import BACKENDS, IDMLaneKeeper, cat_evaluation
from torchrl_frm.envs.attribution import crash_attribution
from torchrl_frm.envs.scenarios import TEST_IDS

SCRIPTED = "idm"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The command line; exits with status 2 and one line on bad input."""
    parser = ArgumentParser(
        description="Re-evaluate a saved policy with CAT's protocol on the test scenes."
    )
    parser.add_argument("run_dir", help="a run folder (record.json + policy.pt), or 'idm'")
    parser.add_argument(
        "--bank-seed", type=int, default=None, help="scene bank (default: the run's)"
    )
    parser.add_argument(
        "--num-scenarios", type=int, default=None, help="first N test scenes (default: the run's)"
    )
    parser.add_argument(
        "--backend", choices=BACKENDS, default=None, help="the simulator (default: the run's)"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--attribution", action="store_true", help="classify every crash and test avoidability"
    )
    parser.add_argument(
        "--reaction-steps",
        type=int,
        nargs="+",
        default=[1, 2, 3, 4],
        help="--attribution: decisions (0.5 s each) before a crash that manoeuvres may start at",
    )
    args = parser.parse_args(argv)
    if min(args.reaction_steps) < 1:
        parser.error(f"--reaction-steps must be >= 1, got {args.reaction_steps}")
    if args.num_scenarios is not None and not 1 <= args.num_scenarios <= len(TEST_IDS):
        parser.error(f"--num-scenarios must be in [1, {len(TEST_IDS)}], got {args.num_scenarios}")
    if args.bank_seed is not None and args.bank_seed < 0:
        parser.error(f"--bank-seed must be >= 0, got {args.bank_seed}")
    if args.run_dir != SCRIPTED:
        for name in missing_files(Path(args.run_dir), (RECORD, POLICY)):
            parser.error(f"{args.run_dir} has no {name}: not a finished run folder (or use 'idm')")
    return args


def run_config(args: argparse.Namespace) -> dict:
    """The run's config (the defaults for ``idm``) with the command line's bank and scene count."""
    if args.run_dir == SCRIPTED:
        cfg = load_config(["logger.backend=none"])
        cfg["env"]["device"] = "cpu"
    else:
        cfg = saved_config(Path(args.run_dir))
    if args.bank_seed is not None:
        cfg["env"]["bank_seed"] = args.bank_seed
    if args.num_scenarios is not None:
        cfg["eval"]["num_scenarios"] = args.num_scenarios
    if args.backend is not None:
        cfg["env"]["backend"] = args.backend
    return cfg


def load_policy(args: argparse.Namespace, cfg: dict, env) -> torch.nn.Module:
    """The run's saved actor (or the scripted IDM keeper)."""
    if args.run_dir == SCRIPTED:
        return IDMLaneKeeper().as_policy()
    return load_networks(Path(args.run_dir), cfg, env, critic=False)[0]


def main(argv: list[str] | None = None) -> dict[str, float]:
    """Evaluate, print a table (or JSON), return the metrics."""
    args = parse_args(argv)
    cfg = run_config(args)
    if args.attribution and cfg["env"]["backend"] != "batched":
        sys.exit("error: --attribution needs the batched backend (env.backend=batched)")
    env = make_eval_env(cfg, torch.device("cpu"))
    policy = load_policy(args, cfg, env)
    torch.manual_seed(0)
    evaluation = cat_evaluation(env, policy, eval_scenarios(cfg))
    metrics = evaluation.summary()
    if args.attribution:
        attribution = crash_attribution(
            env, policy, evaluation, reaction_steps=tuple(args.reaction_steps)
        )
        metrics.update(attribution.summary())
    env.close()
    if args.json:
        print(json.dumps(metrics, sort_keys=True))
    else:
        print(
            f"{args.run_dir}: {cfg['env']['backend']}, bank {cfg['env']['bank_seed']}, "
            f"{cfg['eval']['num_scenarios']} test scenes"
        )
        print(f"  {'metric':<28}{'normal':>10}{'adversarial':>13}")
        names = sorted({key.split("/", 1)[1] for key in metrics})
        for name in names:
            normal, adversarial = metrics.get(f"normal/{name}"), metrics.get(f"adversarial/{name}")
            cells = ["-" if v is None else f"{v:.3f}" for v in (normal, adversarial)]
            print(f"  {name:<28}{cells[0]:>10}{cells[1]:>13}")
    return metrics


if __name__ == "__main__":
    main()
