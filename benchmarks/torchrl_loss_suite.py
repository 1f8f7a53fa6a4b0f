"""TorchRL's own TD3 and SAC loss tests, run against FRMTD3Loss / FRMSACLoss.

    python benchmarks/torchrl_loss_suite.py --rl /path/to/pytorch-rl-checkout [--jobs-k EXPR]

Needs a checkout of pytorch/rl (its ``test/objectives/``); nothing is copied into this tree. In a
scratch folder the script writes, per loss, two edited copies of TorchRL's test module in which
the loss class's import names the FRM subclass instead: one with FRM on (the subclass's default,
``frm_side="both"``), one with FRM off (``frm_side="none"``). It runs each copy and the untouched
module itself (the parent, as a control: a case that fails there fails for a TorchRL version
mismatch, not for the subclass), and prints JSON: per run, passed / failed / skipped and the failed
cases' names. SAC's version-1 cases (a state-value network) are left out: the subclass supports
SAC v2 only and says so at construction.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

SUITES = {  # loss: (TorchRL's test module, its import line, the class selection, FRM class)
    "td3": (
        "test_ddpg.py",
        "from torchrl.objectives import DDPGLoss, TD3BCLoss, TD3Loss",
        "TestTD3 and not TD3BC",
        "FRMTD3Loss",
        "TD3Loss",
    ),
    "sac": (
        "test_sac.py",
        "from torchrl.objectives import CrossQLoss, DiscreteSACLoss, SACLoss",
        "TestSAC and not Discrete and not -1] and not [1]",
        "FRMSACLoss",
        "SACLoss",
    ),
}
SUBCLASS = """
from torchrl_frm import {frm} as _FRM


class {parent}(_FRM):
    def __init__(self, *args, **kwargs):
        kwargs.setdefault("frm_side", "{side}")
        super().__init__(*args, **kwargs)
"""


def edited(source: str, import_line: str, parent: str, frm: str, side: str) -> str:
    """TorchRL's test module with ``parent`` bound to ``frm`` at ``frm_side=side``."""
    if import_line not in source:
        raise ValueError(f"the import line to edit is not in the test module: {import_line!r}")
    kept = import_line.replace(f", {parent}", "")
    return source.replace(import_line, kept + SUBCLASS.format(frm=frm, parent=parent, side=side), 1)


def run_pytest(folder: Path, module: str, selection: str) -> dict:
    """Counts and failed case names of one pytest run."""
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "-q",
            "-rf",
            "-p",
            "no:cacheprovider",
            module,
            "-k",
            selection,
        ],
        cwd=folder,
        capture_output=True,
        text=True,
    )
    tail = result.stdout.splitlines()[-1] if result.stdout else result.stderr[-500:]
    counts = {k: int(n) for n, k in re.findall(r"(\d+) (passed|failed|skipped|error)", tail)}
    failed = sorted(
        line.split()[1].split("::", 1)[1]
        for line in result.stdout.splitlines()
        if line.startswith("FAILED ")
    )
    return {**counts, "failed_cases": failed}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rl", type=Path, required=True, help="a pytorch/rl checkout")
    parser.add_argument("--losses", nargs="+", choices=sorted(SUITES), default=sorted(SUITES))
    args = parser.parse_args(argv)
    tests = args.rl / "test" / "objectives"
    if not tests.is_dir():
        parser.error(f"no test/objectives in {args.rl}")
    report = {}
    with tempfile.TemporaryDirectory() as scratch:
        folder = Path(scratch)
        for path in tests.glob("*.py"):
            shutil.copy(path, folder / path.name)
        for loss in args.losses:
            module, import_line, selection, frm, parent = SUITES[loss]
            source = (tests / module).read_text()
            report[loss] = {"parent": run_pytest(folder, module, selection)}
            for side in ("both", "none"):
                name = f"frm_{side}_{module}"
                (folder / name).write_text(edited(source, import_line, parent, frm, side))
                report[loss][f"frm_side={side}"] = run_pytest(folder, name, selection)
    print(json.dumps(report, indent=1))
    return report


if __name__ == "__main__":
    main()
