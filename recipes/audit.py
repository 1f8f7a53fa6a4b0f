"""The robustness audit of a saved policy, beside the committed variants (`torchrl_frm.audit`).

    python recipes/audit.py run=results/study/cat_seed0
    python recipes/audit.py run=runs/my_run audit.scenes=20 audit.families=[gradient,push]
    python recipes/audit.py run=runs/my_run audit.learned_frames=50000 out=/tmp/card

Runs CAT's protocol on the run's test scenes clean and under each family of ``audit.families``
(gradient attacks, fixed pushes, black-box MAD from ``blackbox_from``, a PA-AD adversary trained
for ``audit.learned_frames`` frames, sensor faults at their middle severities), with the run's
own reward and scenario bank. Writes ``audit.json`` (`torchrl_frm.audit.AuditRecord`),
``card.md`` and ``audit.png`` to ``out``: every cell, the strongest attack per metric, and the
policy beside the committed variants of ``compare`` on the same families. Config:
``recipes/audit.yaml``; bad input exits with status 2 and one line.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from frm_recipes.audit_card import card, committed_comparison, figure
from frm_recipes.config import CONFIG_DIR, ROOT
from frm_recipes.runs import load_record, load_run
from torchrl_frm.audit import AuditConfig, AuditRecord, audit


def load_audit_config(overrides: list[str]) -> dict:
    """``recipes/audit.yaml`` with Hydra ``key=value`` overrides; ValueError with one line."""
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        try:
            composed = compose(config_name="audit", overrides=list(overrides))
        except (HydraException, OmegaConfBaseException) as error:
            raise ValueError(str(error).splitlines()[0]) from None
    cfg = OmegaConf.to_container(composed, resolve=True)
    if not cfg["run"]:
        raise ValueError("run must name a finished run folder: run=results/study/cat_seed0")
    for key in ("run", "transfer_from", "blackbox_from"):
        if cfg[key] and not load_record(_path(cfg[key])).get("finished"):
            raise ValueError(f"{key}: {cfg[key]} is not a finished run")
    return cfg


def _path(value: str) -> Path:
    path = Path(value)
    return path if path.is_absolute() or path.exists() else ROOT / path


def _loss(run: str | None):
    return None if not run else load_run(_path(run))[2]


def run_audit(cfg: dict) -> tuple[AuditRecord, Path]:
    """Audit ``cfg["run"]`` and write its JSON, card and figure; returns the record and folder."""
    run = _path(cfg["run"])
    run_cfg, _, loss, _ = load_run(run)
    settings = dict(cfg["audit"], families=tuple(cfg["audit"]["families"]))
    if not cfg["blackbox_from"]:
        settings["families"] = tuple(f for f in settings["families"] if f != "black-box")
    config = AuditConfig(
        **settings, reward=dict(run_cfg["env"]["reward"]), bank_seed=run_cfg["env"]["bank_seed"]
    )
    record = audit(
        loss,
        config,
        transfer_critic=_loss(cfg["transfer_from"]),
        blackbox_source=_loss(cfg["blackbox_from"]),
        progress=cfg["progress"],
    )
    out = Path(cfg["out"]) if cfg["out"] else run / "audit_card"
    out.mkdir(parents=True, exist_ok=True)
    record.save(out / "audit.json")
    comparison = (
        committed_comparison(record, _path(cfg["compare"]), tuple(cfg["compare_variants"]))
        if cfg["compare"]
        else {}
    )
    (out / "card.md").write_text(card(record, run.name, comparison))
    figure(record, run.name, comparison, out / "audit.png")
    return record, out


def main(argv: list[str] | None = None) -> Path:
    """Parse the overrides, audit, print where the files went; returns the folder."""
    try:
        cfg = load_audit_config(sys.argv[1:] if argv is None else argv)
        if cfg["threads"]:
            torch.set_num_threads(cfg["threads"])
        record, out = run_audit(cfg)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)
    for metric in ("unsafe", "failure"):
        found = record.strongest(metric)
        if found is not None:
            print(f"strongest by {metric}: {found[0]} ({found[1]:.3f})")
    print(f"wrote {out / 'audit.json'}, {out / 'card.md'}, {out / 'audit.png'}")
    return out


if __name__ == "__main__":
    main()
