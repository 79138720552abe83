"""The README and docs/ stand alone: every relative link resolves, every result file, repository
path and test they cite exists, the pages keep their size, and they describe the product, not how
it was made."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tmsp.predictor import TMSPPredictor

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
MAX_LINES = {"README.md": 260, "docs/RESULTS.md": 420}
# [text](target) and ![alt](target); the target ends at whitespace or the closing parenthesis.
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
FENCE = re.compile(r"^(```|~~~).*?^\1", re.MULTILINE | re.DOTALL)
INLINE_CODE = re.compile(r"`[^`\n]*`")


def prose(text: str) -> str:
    """The page without code blocks and inline code, where brackets are not links."""
    return INLINE_CODE.sub("", FENCE.sub("", text))


def relative_links(text: str) -> list[str]:
    """Link targets that point into the repository or the page itself (no scheme such as https: or mailto:)."""
    return [t for t in LINK.findall(prose(text)) if not re.match(r"^[a-z][a-z0-9+.-]*:", t)]


def anchors(markdown: str) -> set[str]:
    """GitHub's anchors of a page's headings: lower case, punctuation dropped, spaces to hyphens."""
    out = set()
    for heading in re.findall(r"^#{1,6}\s+(.+?)\s*#*\s*$", FENCE.sub("", markdown), re.MULTILINE):
        slug = re.sub(r"[^\w\- ]", "", heading.strip().lower().replace("`", "")).replace(" ", "-")
        out.add(slug)
    return out


def page_id(page: Path) -> str:
    return page.relative_to(ROOT).as_posix()


def test_the_link_parser_finds_links_outside_code_only():
    text = "See [a](docs/A.md#x) and ![b](fig.png \"t\") and [web](https://example.org).\n" \
           "`[not](code.md)`\n```\n[nor](block.md)\n```\n[top](#intro)\n"
    assert relative_links(text) == ["docs/A.md#x", "fig.png", "#intro"]
    assert anchors("# Intro\n## The `paper` preset: 5 seeds\n```\n# not a heading\n```\n") == {
        "intro", "the-paper-preset-5-seeds"}


@pytest.mark.parametrize("page", PAGES, ids=page_id)
def test_every_relative_link_resolves(page: Path):
    text = page.read_text(encoding="utf-8")
    broken = []
    for target in relative_links(text):
        path, _, anchor = target.partition("#")
        resolved = (page.parent / path).resolve() if path else page
        if not resolved.exists():
            broken.append(f"{target}: no file {resolved.relative_to(ROOT) if resolved.is_relative_to(ROOT) else resolved}")
        elif anchor and resolved.suffix == ".md" and anchor not in anchors(resolved.read_text(encoding="utf-8")):
            broken.append(f"{target}: no heading #{anchor} in {resolved.name}")
    assert not broken, f"{page_id(page)}: broken links:\n" + "\n".join(broken)


@pytest.mark.parametrize("name, limit", sorted(MAX_LINES.items()))
def test_pages_keep_their_size(name: str, limit: int):
    lines = len((ROOT / name).read_text(encoding="utf-8").splitlines())
    assert lines <= limit, f"{name} has {lines} lines, expected at most {limit}"


@pytest.mark.parametrize("page", PAGES, ids=page_id)
def test_pages_tell_no_development_history(page: Path):
    text = page.read_text(encoding="utf-8")
    found = [
        f"line {n}: {line.strip()}"
        for n, line in enumerate(text.splitlines(), 1)
        if re.search(r"\bsessions?\b|\bpreviously\b|\buntil now\b|\bno longer\b", line, re.IGNORECASE)
    ]
    assert not found, f"{page_id(page)} tells history (the git log holds it):\n" + "\n".join(found)


@pytest.mark.parametrize("page", PAGES, ids=page_id)
def test_every_cited_result_file_exists(page: Path):
    """Paths under docs/bench/ named anywhere on a page, commands included (a * matches as a glob)."""
    text = page.read_text(encoding="utf-8")
    base = ROOT / "docs"  # README and docs/ name them as docs/bench/... or, from docs/, bench/...
    cited = set(re.findall(r"docs/(bench/[\w.*/{},-]+\.json)", text))
    cited |= {m for m in re.findall(r"(?<![\w/])(bench/[\w.*/{},-]+\.json)", text)}
    missing = [c for c in sorted(cited) if not list(base.glob(c))]
    assert not missing, f"{page_id(page)} cites result files that do not exist: {missing}"


def test_every_result_file_is_cited_by_a_page():
    cited = "\n".join(p.read_text(encoding="utf-8") for p in PAGES)
    files = [p for p in (ROOT / "docs" / "bench").rglob("*") if p.is_file()]
    uncited = [p.relative_to(ROOT / "docs").as_posix() for p in files
               if p.relative_to(ROOT / "docs").as_posix() not in cited]
    assert len(files) <= 32, f"docs/bench holds {len(files)} files, expected at most 32"
    assert not uncited, f"docs/bench files no page cites: {uncited}"


# A repository path a page names (commands included), not a placeholder such as scripts/NAME.py.
REPO_PATH = re.compile(r"(?<![\w/.$-])((?:tmsp|tmsp_gym|agents|scripts|tests|tools)/[\w./-]*\w)")
PLACEHOLDERS = {"scripts/NAME.py", "scripts/X.py"}
# test_file.py::test_name, where a name ending in "..." stands for the tests it begins.
CITED_TEST = re.compile(r"\b(test_\w+\.py)::(test_\w+)(\.\.\.)?")
# A test named without its file (the file named before it in the same cell): `test_name` or `test_na...`.
BARE_TEST = re.compile(r"(?<![\w:])`(test_\w+)(\.\.\.)?`")
NOT_TESTS = {"test_extra"}  # a results key (train_tmsp.py --extra-data), spelled like a test


def defines(source: str, name: str, prefix: bool) -> bool:
    """Whether ``source`` defines the test ``name`` (with ``prefix``: a test whose name begins so)."""
    return re.search(rf"^def {name}" + ("" if prefix else r"\("), source, re.MULTILINE) is not None


@pytest.mark.parametrize("page", [*PAGES, ROOT / "CHANGELOG.md"], ids=page_id)
def test_every_cited_repository_path_exists(page: Path):
    cited = set(REPO_PATH.findall(page.read_text(encoding="utf-8"))) - PLACEHOLDERS
    missing = sorted(p for p in cited if not (ROOT / p).exists())
    assert not missing, f"{page_id(page)} names paths that do not exist: {missing}"


@pytest.mark.parametrize("page", PAGES, ids=page_id)
def test_every_cited_test_exists(page: Path):
    text = page.read_text(encoding="utf-8")
    all_tests = "\n".join(f.read_text(encoding="utf-8") for f in sorted((ROOT / "tests").glob("test_*.py")))
    missing = []
    for file, name, dots in CITED_TEST.findall(text):
        source = ROOT / "tests" / file
        if not source.exists() or not defines(source.read_text(encoding="utf-8"), name, bool(dots)):
            missing.append(f"{file}::{name}{dots}")
    missing += [f"{name}{dots}" for name, dots in BARE_TEST.findall(text)
                if name not in NOT_TESTS and not defines(all_tests, name, bool(dots))]
    assert not missing, f"{page_id(page)} cites tests that do not exist: {missing}"


def test_the_cited_test_patterns_read_files_names_and_prefixes():
    text = "`test_a.py::test_one`, `test_b.py::test_two_...`, test_c.py alone, then `test_three`, `test_fo...`"
    assert CITED_TEST.findall(text) == [("test_a.py", "test_one", ""), ("test_b.py", "test_two_", "...")]
    assert BARE_TEST.findall(text) == [("test_three", ""), ("test_fo", "...")]
    assert defines("def test_one(x):\n", "test_one", False) and not defines("def test_one_more():\n", "test_one", False)
    assert defines("def test_one_more():\n", "test_one", True)


def section_code(markdown: str, heading: str, language: str = "python") -> str:
    """The first fenced block of ``language`` under the heading ``## heading``."""
    section = ("\n" + markdown).split(f"\n## {heading}\n", 1)[1].split("\n## ", 1)[0]
    match = re.search(rf"^```{language}\n(.*?)^```", section, re.MULTILINE | re.DOTALL)
    assert match, f"no {language} block under '## {heading}'"
    return match.group(1)


def test_section_code_takes_the_block_of_its_section():
    text = "## A\n```python\nx = 1\n```\n## B\ntext\n```bash\nls\n```\n```python\ny = 2\n```\n"
    assert section_code(text, "B") == "y = 2\n"
    assert section_code(text, "A") == "x = 1\n"


@pytest.mark.sim
def test_the_readme_quick_start_runs_as_written(tmp_path: Path):
    """The "Wrap your own policy" example, run from outside the repository: the filter rejects its
    chunk (TCP straight down, no grasp) and says why."""
    script = tmp_path / "quick_start.py"
    script.write_text(section_code((ROOT / "README.md").read_text(encoding="utf-8"), "Wrap your own policy"))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    run = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env, stdin=subprocess.DEVNULL,
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    p_success, reason, executed = run.stdout.split()[-3:]
    threshold = TMSPPredictor.from_pretrained().threshold  # every candidate scored below the shipped point
    assert float(p_success) < threshold and reason == "replans_exhausted" and executed == "False", run.stdout
