"""The docs site's pages: the nav covers them and the getting-started commands are the README's."""

import re
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]


def commands(page: Path) -> list[str]:
    return [
        line.strip()
        for line in page.read_text().splitlines()
        if line.startswith("    python3 -m venv")
    ]


def test_getting_started_shows_the_readmes_two_commands():
    readme = commands(ROOT / "README.md")
    assert len(readme) == 2 and commands(ROOT / "docs" / "getting-started.md") == readme
    assert readme[0].endswith("python recipes/cat_frm.py")
    assert readme[1].endswith("&& OMP_NUM_THREADS=1 python -m pytest -q -n 2")


def test_the_nav_lists_every_page_and_only_existing_ones():
    # mkdocs.yml's python tags are not used: plain YAML is enough
    nav = yaml.safe_load((ROOT / "mkdocs.yml").read_text())["nav"]
    pages = [next(iter(entry.values())) for entry in nav]
    on_disk = sorted(p.name for p in (ROOT / "docs").glob("*.md"))
    assert sorted(pages) == on_disk


def test_every_ci_step_is_in_ci_run():
    script = (ROOT / ".ci" / "run").read_text()
    for step in (
        "ruff check .",
        "mkdocs build --strict",
        "cffconvert --validate -i CITATION.cff",
        "\nOMP_NUM_THREADS=1 python -m pytest -q -n 2\n",  # the README's test command
    ):
        assert step in script, step
    # that command is the whole suite: nothing deselects the slow tests by default
    addopts = re.search(r"^addopts = (.*)$", (ROOT / "pyproject.toml").read_text(), re.M)
    assert addopts is None or "-m" not in addopts[1].strip("\"'").split()
    assert "-m slow" not in script
    # cluster: the grid's tests of submitit's executor; metadrive: the MetaDrive backend's tests
    extras = r"test,recipes,docs,cluster,metadrive"
    assert re.search(rf'pip install -q -c constraints.txt -e "\.\[{extras}\]"', script)
