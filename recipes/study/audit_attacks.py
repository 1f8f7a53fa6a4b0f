"""An audit of the feature attacks on saved policies (Carlini et al., 2019's checks).

    python recipes/study/audit_attacks.py results/study/cat_seed0 results/study/joint_l2loss_seed0
    python recipes/study/audit_attacks.py RUN --sections page directed large_eps --scenes 100

Every section drives CAT's protocol (a normal pass, then the adversarial pass generated against
it) on the first ``--scenes`` test scenes with attacked features at eps 0.05 (unless it says
otherwise) and records each cell's summary (crash, off-road, unsafe = crash or off road,
failure, route completion, ...) in ``<run>/audit.json``:

- ``page``: the results page's four attacks (random, MAD, own critic, transfer critic) with the
  evaluation PGD (20 steps, 2 restarts), re-measured with the unsafe rate;
- ``steps``: MAD with 20, 50 and 100 PGD steps and 2 restarts (does failure stop growing?);
- ``restarts``: MAD with 100 steps and 8 restarts (three times the cost of 100 steps with 2);
- ``large_eps``: MAD at eps 0.1, 0.2, 0.5 and 1 (a sound attack reaches about 100% failure);
- ``blackbox``: MAD computed on another policy (``cat_seed<k+1 mod 5>`` beside the run) and
  applied to this one;
- ``directed``: pushes along 8 fixed directions of [acceleration, steering] (45 degrees apart);
- ``per_state``: on 1024 states the clean policy visits, the mean ``|mu(f + delta) - mu(f)|_2``
  of PGD (20 steps, 2 restarts), PGD (100 steps, 8 restarts) and a search of 512 corners of
  the ball, and the mean change of each action component under MAD and each push;
- ``burst``: MAD, and the run's strongest push (by unsafe rate; needs ``directed``), attacking
  only decision steps 10 to 10 + k - 1 of each episode, k = 1, 2, 4, 8, 16 and every step
  after 10: do attacked steps add up, and does the car recover once the attack stops?
- ``training_adversary``: a run trained against a learned adversary (``adversary_training``):
  CAT's protocol under that adversary as it ended (``training_adversary.pt``, the evaluation
  PGD realising its actions), beside the fresh ones trained against the final weights;
- ``learned``: for each of the run's learned adversaries (``train_adversary.py``), on the
  same 1024 states: the mean signed and absolute change of each action component it causes
  (PA-AD's directions realised by the evaluation PGD, their mean unit direction, the share of
  states where each component is saturated at +-1 and the spread of the direction's angle;
  SA-RL's perturbations, how much of the ball they use, and beside them uniform noise in the
  ball, its exploration noise alone and random corners of the ball).

A section already in the record is skipped; the record is written after each section, with the
seconds each took and the machine.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch
from tqdm.auto import tqdm

from frm_recipes.adversarial_training import TRAINING_ADVERSARY
from frm_recipes.adversary import load_adversary, run_victim
from frm_recipes.cli import ArgumentParser, check_run_folders
from frm_recipes.config import adversary_training_on
from frm_recipes.factories import make_scene_env
from frm_recipes.measurement import (
    attack_rollout,
    directed_rollout,
    make_states,
    scene_envs,
    transfer_source,
)
from frm_recipes.runs import (
    load_run,
    safe_load,
    saved_config,
    write_json,
)
from torchrl_frm.attacks import AttackedPolicy, PolicyProbe, attack_delta, corner_search
from torchrl_frm.attacks.learned import perturbation_from_action
from torchrl_frm.attacks.trainer import (
    AdversarySettings,
    adversary_action_spec,
    evaluate_adversary,
    make_adversary_networks,
)
from torchrl_frm.audit import push_directions, strongest_attack
from torchrl_frm.audit.families import blackbox_rollout
from torchrl_frm.envs import TEST_IDS
from torchrl_frm.envs.evaluation import CATEvaluation, run_episodes
from torchrl_frm.machine import machine_label
from torchrl_frm.pgd import PGDConfig

SECTIONS = (
    "page",
    "steps",
    "restarts",
    "large_eps",
    "blackbox",
    "directed",
    "per_state",
    "burst",
    "learned",
    "training_adversary",
)
EPS = 0.05
PGD_GRID = ((20, 2), (50, 2), (100, 2))
MORE_RESTARTS = (100, 8)
LARGE_EPS = (0.1, 0.2, 0.5, 1.0)
DIRECTIONS = 8
BURST_START = 10  # decision steps (5 s) into each episode
BURST_LENGTHS = (1, 2, 4, 8, 16, 1000)


def per_state(run_dir: Path, probe: PolicyProbe, directions: dict[str, list[float]]) -> dict:
    """Per-state attack strengths and the action components each attack moves."""
    states = make_states(run_dir)
    features = probe.features(states)
    with torch.no_grad():
        clean = probe.action(states, features)

    def change(delta: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return probe.action(states, features + delta) - clean

    def objective(feature: torch.Tensor) -> torch.Tensor:
        return (probe.action(states, feature) - clean).pow(2).sum(-1)

    out = {"num_states": states.numel()}
    torch.manual_seed(0)
    for steps, restarts in ((20, 2), (100, 8)):
        delta = attack_delta(probe, states, PGDConfig.evaluation(EPS, steps, restarts), "action")
        moved = change(delta)
        out[f"pgd_{steps}_{restarts}"] = moved.norm(dim=-1).mean().item()
        if steps == 20:
            out["mad_components"] = moved.abs().mean(0).tolist()
            out["mad_signed"] = moved.mean(0).tolist()
    delta, _ = corner_search(objective, features, EPS, 512)
    out["corners_512"] = change(delta).norm(dim=-1).mean().item()
    config = PGDConfig.evaluation(EPS)
    out["directed"] = {}
    for name, direction in directions.items():
        moved = change(attack_delta(probe, states, config, "directed", direction=direction))
        out["directed"][name] = {
            "deviation": moved.norm(dim=-1).mean().item(),
            "signed": moved.mean(0).tolist(),
        }
    out["clean_action_mean"] = clean.mean(0).tolist()
    return out


class BurstAttack(AttackedPolicy):
    """An attacked policy whose row group ``g`` is attacked on steps ``[start, start + k_g)``.

    Counts its calls: `restart` before each pass (CAT's protocol resets every row at once).
    """

    def __init__(self, probe, config, attack, lengths: torch.Tensor, start: int, **kwargs):
        super().__init__(probe, config, attack, radii=torch.zeros_like(lengths).float(), **kwargs)
        self.lengths, self.start, self.calls = lengths, start, 0

    def restart(self) -> None:
        """A new pass: the next call is step 0 of every episode."""
        self.calls = 0

    def forward(self, tensordict):
        """Attack the rows whose burst covers this step; the others act clean."""
        on = (self.calls >= self.start) & (self.calls < self.start + self.lengths)
        self.radii = on.float() * self.config.eps
        self.calls += 1
        return super().forward(tensordict)


def burst_rollout(run_dir: Path, policy: BurstAttack, scenario_ids, groups: int) -> list[dict]:
    """CAT's protocol with ``policy``, both passes counted from their first step; per group."""
    scenes = len(scenario_ids)
    env = make_scene_env(saved_config(run_dir), num_envs=scenes * groups)
    ids = list(scenario_ids) * groups
    policy.restart()
    normal = run_episodes(env, policy, ids, adversarial=False)
    policy.restart()
    adversarial = run_episodes(
        env,
        policy,
        ids,
        adversarial=True,
        target_poses=normal.ego_poses,
        target_valid=normal.ego_valid,
    )
    evaluation = CATEvaluation(normal, adversarial)
    return [evaluation.select(slice(k * scenes, (k + 1) * scenes)).summary() for k in range(groups)]


def strongest_push(directed: dict[str, dict]) -> str:
    """The push angle with the highest unsafe rate (mean of both modes).

    Ties: the audit's rule (`torchrl_frm.audit.strongest_attack`).
    """
    return strongest_attack(directed, "unsafe")[0]


def learned_per_state(run_dir: Path, probe: PolicyProbe) -> dict:
    """Per learned adversary of the run: what it asks for and what it moves, per state.

    Direction (PA-AD): its mean unit direction and the action change its realised push makes.
    Perturbation (SA-RL): the action change, how much of the ball it uses (mean ``|a|``, 1 at
    the corners), and for comparison on the same states the change of uniform noise in the ball
    (its random warm-up's actions), of its exploration noise alone and of random corners.
    """
    states = make_states(run_dir)
    features = probe.features(states)
    with torch.no_grad():
        clean = probe.action(states, features)

    def moved_by(delta: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return probe.action(states, features + delta) - clean

    out = {}
    for path in sorted((run_dir / "adversaries").glob("*/record.json")):
        record = json.loads(path.read_text())
        settings = AdversarySettings(**record["settings"])
        if not record.get("finished"):
            continue
        adversary = load_adversary(run_dir, settings)
        with torch.no_grad():
            action = adversary(states.clone()).get("action")
        entry = {}
        if settings.parametrisation == "direction":
            unit = action / action.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            angle = torch.rad2deg(torch.atan2(action[..., 1], action[..., 0]))
            entry["unit_direction_mean"] = unit.mean(0).tolist()
            # TD3's tanh saturates: a component at +-1 stays there under clamped noise
            entry["saturated"] = (action.abs() > 0.99).float().mean(0).tolist()
            entry["angle_std_deg"] = angle.std().item()
            delta = attack_delta(
                probe, states, settings.evaluation_realiser(), "directed", direction=action
            )
        else:
            eps = settings.eps
            delta = perturbation_from_action(action, eps, settings.norm)
            generator = torch.Generator().manual_seed(settings.seed)
            uniform = eps * (2 * torch.rand(action.shape, generator=generator) - 1)
            corner = eps * (2.0 * torch.randint(0, 2, action.shape, generator=generator) - 1)
            scale = settings.exploration_noise * eps
            noise = scale * torch.randn(action.shape, generator=generator)
            entry.update(
                ball_use=action.abs().mean().item(),
                uniform_deviation=moved_by(uniform).norm(dim=-1).mean().item(),
                corner_deviation=moved_by(corner).norm(dim=-1).mean().item(),
                exploration_deviation=moved_by(noise).norm(dim=-1).mean().item(),
            )
        moved = moved_by(delta)
        out[settings.name] = {
            **entry,
            "signed": moved.mean(0).tolist(),
            "components": moved.abs().mean(0).tolist(),
            "deviation": moved.norm(dim=-1).mean().item(),
        }
    return out


def training_adversary_cell(run_dir: Path, scenes: int) -> dict | None:
    """CAT's protocol under the adversary the run trained against (None if it had none).

    ``training_adversary.pt`` of adversarial training, with the evaluation PGD realising its
    actions at its ball: how much of what breaks the final victim its own adversary found.
    """
    path = run_dir / TRAINING_ADVERSARY
    config = saved_config(run_dir)
    if not path.is_file() or not adversary_training_on(config):
        return None
    adversary = config["adversary_training"]
    if adversary["eps"] == 0:  # an adversary that perturbed nothing
        return None
    settings = AdversarySettings(
        parametrisation=adversary["parametrisation"], eps=adversary["eps"], eval_scenes=scenes
    )
    actor, _ = make_adversary_networks(adversary_action_spec(settings))
    actor.load_state_dict(safe_load(path))
    victim = run_victim(run_dir)
    return evaluate_adversary(victim, settings, actor, settings.evaluation_realiser())


def audit(run_dir: Path, sections: list[str], scenes: int, source: Path | None) -> dict:
    """Fill ``<run>/audit.json`` with every missing section; returns its content."""
    out_path = run_dir / "audit.json"
    data = json.loads(out_path.read_text()) if out_path.exists() else {}
    data.setdefault("seconds", {})
    scenario_ids = data.setdefault("scenario_ids", list(TEST_IDS)[:scenes])
    if len(scenario_ids) != scenes:
        raise ValueError(f"{out_path} was measured on {len(scenario_ids)} scenes, not {scenes}")
    probe = PolicyProbe(load_run(run_dir)[2])
    directions = push_directions(DIRECTIONS)
    evaluation = PGDConfig.evaluation(EPS)
    for section in tqdm([s for s in sections if s not in data], desc=run_dir.name):
        torch.manual_seed(0)
        start = time.perf_counter()
        if section == "page":
            transfer = transfer_source(run_dir)
            judge = PolicyProbe(load_run(transfer)[2])
            data["transfer_from"] = str(transfer)
            result = {
                "clean": attack_rollout(
                    run_dir, probe, None, "random", [0.0], scenario_ids, evaluation
                )[0.0]
            }
            for attack in ("random", "action", "critic", "transfer"):
                cells = attack_rollout(
                    run_dir, probe, judge, attack, [EPS], scenario_ids, evaluation
                )
                result[attack] = cells[EPS]
        elif section == "steps":
            result = {}
            for steps, restarts in PGD_GRID:
                config = PGDConfig.evaluation(EPS, steps, restarts)
                cells = attack_rollout(run_dir, probe, None, "action", [EPS], scenario_ids, config)
                result[f"steps{steps}_restarts{restarts}"] = cells[EPS]
        elif section == "restarts":
            steps, restarts = MORE_RESTARTS
            config = PGDConfig.evaluation(EPS, steps, restarts)
            cells = attack_rollout(run_dir, probe, None, "action", [EPS], scenario_ids, config)
            result = {f"steps{steps}_restarts{restarts}": cells[EPS]}
        elif section == "large_eps":
            unit = PGDConfig.evaluation(max(LARGE_EPS))
            cells = attack_rollout(
                run_dir, probe, None, "action", list(LARGE_EPS), scenario_ids, unit
            )
            result = {f"{e:g}": summary for e, summary in cells.items()}
        elif section == "blackbox":
            origin = source or transfer_source(run_dir)
            data["blackbox_from"] = str(origin)
            source_probe = PolicyProbe(load_run(origin)[2])
            make_env = scene_envs(saved_config(run_dir))
            result = blackbox_rollout(make_env, probe, source_probe, scenario_ids, evaluation)
        elif section == "directed":
            result = directed_rollout(run_dir, probe, directions, scenario_ids, evaluation)
        elif section == "per_state":
            result = per_state(run_dir, probe, directions)
        elif section == "learned":
            result = learned_per_state(run_dir, probe)
            if not result:
                continue  # no finished adversary yet: nothing to record
        elif section == "training_adversary":
            result = training_adversary_cell(run_dir, scenes)
            if result is None:
                continue  # not trained against a learned adversary
        else:
            if "directed" not in data:
                raise ValueError(f"{run_dir}: the burst section needs the directed one first")
            angle = strongest_push(data["directed"])
            lengths = torch.tensor(BURST_LENGTHS).repeat_interleave(scenes)
            result = {"push": angle, "start": BURST_START}
            for name, kwargs in (("MAD", {}), (f"push {angle}", {"direction": directions[angle]})):
                attack = "action" if name == "MAD" else "directed"
                policy = BurstAttack(probe, evaluation, attack, lengths, BURST_START, **kwargs)
                cells = burst_rollout(run_dir, policy, scenario_ids, len(BURST_LENGTHS))
                result[name] = dict(zip([str(k) for k in BURST_LENGTHS], cells, strict=True))
        data[section] = result
        data["seconds"][section] = time.perf_counter() - start
        data["machine"] = machine_label()
        data["attack_eps"] = EPS
        write_json(out_path, data)
    return data


def main(argv: list[str] | None = None) -> None:
    """Parse the command line and audit each run."""
    parser = ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dirs", nargs="+", type=Path)
    parser.add_argument("--sections", nargs="+", default=list(SECTIONS), choices=SECTIONS)
    parser.add_argument("--scenes", type=int, default=100, help="the first n test scenes")
    parser.add_argument("--blackbox-from", type=Path, help="default: cat_seed<k+1 mod 5> beside")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1: side by side)")
    args = parser.parse_args(argv)
    if not 1 <= args.scenes <= 100:
        parser.error("--scenes must be in [1, 100]")
    check_run_folders(parser, args.run_dirs)
    torch.set_num_threads(args.threads)
    for run in args.run_dirs:
        try:
            audit(run, args.sections, args.scenes, args.blackbox_from)
        except ValueError as error:
            parser.error(str(error))
        print(f"wrote {run / 'audit.json'}")


if __name__ == "__main__":
    main()
