"""The README and docs/ describe the system as it is: no lab-notebook history, no first person,
no paths to files a clone does not have, and the product contract in the repository."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
#: folders a path in the docs may start with and must then exist under (out/ and data/ are
#: what the documented commands write)
REPO_FOLDERS = ("uniad", "cli", "world", "model", "export", "runtime", "service", "clients",
                "metrics", "bench", "tools", "tests", "docs", "models", "examples")  # fmt: skip


def _prose(text: str) -> str:
    """The text without fenced code blocks and inline code."""
    text = re.sub(r"```.*?```", "", text, flags=re.S)
    return re.sub(r"`[^`\n]*`", "", text)


@pytest.mark.parametrize("path", DOCS, ids=lambda p: p.name)
def test_no_history_narrative_or_first_person(path: Path) -> None:
    text = path.read_text()
    prose = _prose(text)
    problems = []
    for pattern, what in (
        (r"\b[Ss]ession \d", "a session number"),
        (r"\bsince session\b", "a session number"),
        (
            r"\b[Rr]un \d{1,2}\b(?! (?:threads?|workers?|frames?|times?|s\b))",
            "a training-run number",
        ),
        (r"(?<![\w/'-])(?:I|I'm|I've|I'd)(?![\w/'-])", "first person"),
        (r"(?<![\w/-])(?:my|me|mine)(?![\w/-])", "first person"),
    ):
        problems += [f"{what}: {m.group(0)!r}" for m in re.finditer(pattern, prose)]
    for pattern, what in (
        (r"(?<![\w/.-])runs/", "a runs/ path no clone has"),
        (
            r"\.\./shared|(?<![\w-])shared/(?:docs|reference|fidelity)",
            "a path outside the repository",
        ),
    ):
        problems += [f"{what}: {m.group(0)!r}" for m in re.finditer(pattern, text)]
    assert not problems, f"{path.name}: " + "; ".join(problems[:20])


@pytest.mark.parametrize("path", DOCS, ids=lambda p: p.name)
def test_repository_paths_named_in_the_docs_exist(path: Path) -> None:
    text = path.read_text()
    folders = "|".join(REPO_FOLDERS)
    missing = []
    for m in re.finditer(rf"(?<![\w/.-])((?:{folders})/[\w/.-]*\w)", text):
        name = m.group(1).rstrip(".")
        if "*" in name or "{" in name or name.endswith("/NNNNNN.png"):
            continue
        if not (ROOT / name).exists():
            missing.append(name)
    assert not missing, f"{path.name} names paths that do not exist: {sorted(set(missing))}"


def test_the_contract_is_in_the_repository() -> None:
    contract = ROOT / "docs" / "ARCHITECTURE.md"
    assert contract.exists()
    text = contract.read_text()
    for section in ("## Service contract", "## Command line", "## Conventions"):
        assert section in text
    assert (ROOT / "CHANGELOG.md").exists()
