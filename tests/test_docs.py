"""The README is the entry and the docs hold the rest: links resolve, the results table is generated, CI says the same."""

from __future__ import annotations

import importlib.util
import re
import shlex
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
DOCS = ROOT / "docs"
PAGES = [README, *sorted(DOCS.glob("*.md"))]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^```.*?^```", re.M | re.S)


def prose(path: Path) -> str:
    """The page without its fenced code blocks (their lines are neither links nor headings)."""
    return FENCE.sub("", path.read_text("utf-8"))


def slug(heading: str) -> str:
    """The anchor a Markdown heading gets on a forge: lower case, punctuation dropped, spaces to hyphens.

    >>> slug("The paper specialist: SmolLM2-135M + LoRA (paper protocol)")
    'the-paper-specialist-smollm2-135m--lora-paper-protocol'
    >>> slug("`controlagent design`: let an agent design the controller")
    'controlagent-design-let-an-agent-design-the-controller'
    """
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every anchor of a page's headings, a repeated one numbered as a forge does (``-1``, ``-2``)."""
    seen: dict[str, int] = {}
    out = set()
    for match in re.finditer(r"^#{1,6} (.+)$", prose(path), re.M):
        base = slug(match.group(1))
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def links(path: Path) -> list[str]:
    """The relative links of a page (web and mail links left out)."""
    return [t for t in LINK.findall(prose(path)) if not re.match(r"[a-z]+:", t)]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves_to_a_file_and_anchor(page: Path) -> None:
    broken = []
    for target in links(page):
        file, _, anchor = target.partition("#")
        dest = (page.parent / file).resolve() if file else page
        if not dest.exists():
            broken.append(f"{target}: no such file")
        elif anchor and (dest.suffix != ".md" or anchor not in anchors(dest)):
            broken.append(f"{target}: no such anchor")
    assert broken == []


def test_every_docs_page_is_reachable_from_the_docs_index() -> None:
    index = {(DOCS / t.partition("#")[0]).resolve() for t in links(DOCS / "README.md")}
    assert [p.name for p in DOCS.glob("*.md") if p.name != "README.md" and p.resolve() not in index] == []


def test_readme_is_an_entry_with_the_setup_commands_near_the_top() -> None:
    lines = README.read_text("utf-8").splitlines()
    assert len(lines) <= 300
    top = "\n".join(lines[:80])
    assert "pip install" in top and "pytest" in top


def ci_commands() -> tuple[str, str, str]:
    """(install, demo, test) as ``.ci/run`` runs them, pip's ``-q`` left out."""
    ci = (ROOT / ".ci" / "run").read_text("utf-8").splitlines()
    install = next(line for line in ci if line.startswith("python3 -m venv .venv"))
    demo = next(line for line in ci if line.startswith("controlagent evaluate"))
    test = next(line for line in ci if line.startswith("pytest"))
    return install.replace(" -q ", " "), demo, test


def test_ci_runs_the_readme_install_and_test_commands() -> None:
    install, demo, test = ci_commands()
    top = README.read_text("utf-8").splitlines()[:80]
    assert f"{install} && {demo}" in top, "the README's install + demo line is not what CI runs"
    assert test in top, "the README's test command is not what CI runs"
    assert shlex.split(test)[:3] == ["pytest", "-m", "slow or not slow"]


def results_table() -> ModuleType:
    spec = importlib.util.spec_from_file_location("results_table", ROOT / "bench" / "results_table.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_readme_results_table_is_the_generated_one() -> None:
    module = results_table()
    assert module.readme_table(README.read_text("utf-8")) == module.table()
    assert README.read_text("utf-8").count(module.START) == 1


def test_every_number_of_the_results_table_is_a_recorded_overall_score() -> None:
    module = results_table()
    recorded = set()
    for path in (ROOT / "models").glob("*.provenance.json"):
        record = module.json.loads(path.read_text("utf-8"))
        for measurement in record.get("controleval", {}).values():
            recorded |= {f"{run['asr']['overall']:.1f}" for run in measurement["runs"].values()}
    cells = [c.strip() for line in module.table().splitlines()[2:] for c in line.split("|")[3:-1]]
    assert cells and all(c == "-" or c in recorded for c in cells)
    assert any(c != "-" for c in cells)


def test_the_layout_page_names_every_module() -> None:
    text = (DOCS / "layout.md").read_text("utf-8")
    missing = []
    for folder in ("controlagent", "controleval", "finetune"):
        section = text[text.index(f"## `{folder}/`"):]
        section = section[:section.find("\n## ", 1) if "\n## " in section[1:] else None]
        missing += [str(p.relative_to(ROOT)) for p in sorted((ROOT / folder).rglob("*.py"))
                    if p.name != "__init__.py" or p.parent == ROOT / folder
                    if f"`{p.name}`" not in section]
    assert missing == []
