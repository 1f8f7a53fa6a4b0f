"""The study's results page from the committed records: Tables I and II, Figs 2 and 3, claims.

    python recipes/study/report.py [--study results/study] [--out docs/results.md]
        [--choosing <beside --out>/choosing.md] [--costs results/benchmarks/frm_update.json]

Reads ``<study>/<variant>_seed<k>/record.json`` and ``robustness.json`` (written by
``recipes/study/measure.py``) and, when present, the eps sweep's ``<study>/sweep/*/record.json``
(and ``robustness.json``, from ``python recipes/study/measure.py results/study/sweep/*/``);
trains nothing. Writes the Markdown page and its PNGs (``docs/figures/study_*.png``), and the
"Choosing an FRM setting" page (every variant's driving, failure under attack and update cost,
the last from the update-cost benchmark's record). The MetaDrive section reads
``metadrive.json`` (``recipes/study/measure_metadrive.py``) of the study's cat, joint_l2loss,
atla_l2loss and joint_atla runs (the reference drivers are cat seeds 0-2), of the drivers
trained on MetaDrive (``<study>/../metadrive/driver_seed*``, cat, and ``joint_l2loss_seed*``)
and of cat and joint_l2loss trained on the batched simulator with MetaDrive's car fitted or
randomised (the ``*_calibrated`` and ``*_randomised`` presets, shown there only).
Deterministic: the same records give the same page byte for byte (fixed bootstrap seed, no
timestamps).

The work is done by ``frm_recipes.report`` (loading, statistics, claims, tables, figures, and
the page with its prose template). Statistics: per run, the closed-loop figure is the mean of
its last 5 evaluations (``record.json``'s ``final``); across seeds, mean +- sample std. A
claim's verdict comes from scipy's percentile bootstrap (10,000 resamples of the seeds of each
variant, independently) of the statistic the claim is about: *held* when the 95% interval lies
on the claimed side of its threshold, *not held* when it lies on the other side, *inconclusive*
otherwise or when fewer than 2 seeds of a variant exist. Beyond the paper: the critics'
calibration (value bias), the eps sweep against its training eps, and Spearman's rank
correlation of each run's crash rate with its speed, value bias and gradient norm (a bootstrap
over runs).
"""

from __future__ import annotations

from pathlib import Path

from frm_recipes.cli import ArgumentParser
from frm_recipes.config import ROOT, robust_presets
from frm_recipes.report.choosing import load_costs, render_choosing
from frm_recipes.report.loading import load_study
from frm_recipes.report.page import render
from frm_recipes.report.transfer import SOURCE_PRESETS, training_sources

TRANSFER_PRESETS = ("joint_l2loss", "atla_l2loss", "joint_atla")
"""The presets beside cat in the MetaDrive section (the default, and training against a learned
adversary with and without FRM)."""


def main(argv: list[str] | None = None) -> Path:
    """Parse the command line and write the page."""
    parser = ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--study", type=Path, default=ROOT / "results" / "study")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results.md")
    parser.add_argument(
        "--choosing", type=Path, default=None, help="default: choosing.md beside --out"
    )
    parser.add_argument(
        "--costs", type=Path, default=ROOT / "results" / "benchmarks" / "frm_update.json"
    )
    args = parser.parse_args(argv)
    if not args.study.is_dir():
        parser.error(f"no study folder at {args.study}")
    runs = load_study(args.study)
    presets = load_study(args.study, tuple(robust_presets()))
    beyond = {name: group for name, group in presets.items() if name not in SOURCE_PRESETS}
    results = args.study.parent
    transfer = {"cat": runs.get("cat", [])}
    transfer.update({n: beyond[n] for n in TRANSFER_PRESETS if n in beyond})
    on_metadrive = load_study(results / "metadrive", ("driver", "joint_l2loss"))
    trained = on_metadrive.get("driver", [])
    sources = training_sources(
        {**runs, **presets}, {"cat": trained, "joint_l2loss": on_metadrive.get("joint_l2loss", [])}
    )
    page = args.out
    page.parent.mkdir(parents=True, exist_ok=True)
    page.write_text(
        render(runs, page.parent / "figures", page, args.study, beyond, transfer, trained, sources)
    )
    print(f"wrote {page}")
    if args.costs.is_file():
        choosing = args.choosing or page.with_name("choosing.md")
        costs = _relative_to_root(args.costs)
        choosing.write_text(render_choosing({**runs, **beyond}, load_costs(args.costs), costs))
        print(f"wrote {choosing}")
    return page


def _relative_to_root(path: Path) -> str:
    path = path.resolve()
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


if __name__ == "__main__":
    main()
