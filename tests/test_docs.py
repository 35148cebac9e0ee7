"""The README and docs/ agree with the code (Datasette-style: docs checked by tests).

A newcomer trusts the house table, the command list and the benchmark list; each of these
tests fails when the code moves on and the words do not.
"""
import re
from pathlib import Path

import pytest

from backend.cli import build_parser

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()
DOCS = {p.relative_to(ROOT).as_posix(): p.read_text() for p in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]}


def section(text: str, title: str) -> str:
    m = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## |\Z)", text, re.S | re.M)
    assert m, f"README has no '## {title}' section"
    return m.group(1)


def cli_commands() -> set[str]:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    return set(sub.choices)


def test_every_cli_command_is_in_the_readme_and_every_named_command_exists():
    text = section(README, "The command line")
    # Commands are written as `name ...` in backticks: the first word of each code span.
    spans = [re.sub(r"^tableside\s+", "", span) for span in re.findall(r"`([^`]+)`", text)]
    named = {span.split()[0] for span in spans if span.strip()}
    commands = cli_commands()
    assert commands - named == set(), f"CLI commands missing from the README: {sorted(commands - named)}"
    # Everything the README presents as a command must be one (flags and file names are not).
    claimed = {n for n in named if re.fullmatch(r"[a-z][a-z-]*", n)}
    assert claimed - commands == set(), f"README names commands that do not exist: {sorted(claimed - commands)}"


def test_every_folder_in_the_house_table_exists():
    table = section(README, "The house")
    paths = re.findall(r"`([\w./-]+)`", "\n".join(l.split("|")[1] for l in table.splitlines() if l.startswith("| `")))
    assert len(paths) >= 10, paths
    missing = [p for p in paths if not (ROOT / p).exists()]
    assert missing == [], f"the house table names paths that do not exist: {missing}"


def test_every_top_level_code_folder_is_in_the_house_table():
    table = section(README, "The house")
    for folder in ["backend", "drivers", "frontend", "tests", "bench", "migrations", "examples", "docs"]:
        assert f"`{folder}/" in table, f"{folder}/ is not described in the house table"


def test_every_benchmark_is_listed_with_its_peer():
    text = section(README, "Benchmarks")
    scripts = sorted(p.name for p in (ROOT / "bench").glob("*.py") if not p.name.startswith("_"))
    assert scripts, "no benchmarks found"
    missing = [s for s in scripts if f"`{s}`" not in text]
    assert missing == [], f"benchmarks missing from the README: {missing}"


@pytest.mark.parametrize("doc", sorted(DOCS))
def test_relative_links_resolve(doc):
    base = (ROOT / doc).parent
    links = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", DOCS[doc])
    broken = [l for l in links if not re.match(r"[a-z]+:", l) and not (base / l).exists()]
    assert broken == [], f"{doc}: broken relative links {broken}"


def test_make_targets_named_in_the_readme_exist():
    makefile = (ROOT / "Makefile").read_text()
    targets = set(re.findall(r"^([a-z][\w-]*):", makefile, re.M))
    named = set(re.findall(r"make ([a-z][\w-]*)", README))
    assert named and named <= targets, f"README names make targets that do not exist: {sorted(named - targets)}"


def test_every_api_route_named_in_the_readme_exists():
    from backend.app import create_app
    app = create_app()
    routes = set(app.openapi()["paths"])
    named = set(re.findall(r"`(?:[A-Z]+(?:`/`[A-Z]+)? )?(/api/[^`?\s]*)", README))
    assert len(named) >= 10, named
    # WebSocket routes are not in OpenAPI: one that accepts a connection exists.
    from fastapi.testclient import TestClient
    with TestClient(app) as client:
        for path in sorted(named - routes):
            try:
                with client.websocket_connect(path):
                    routes.add(path)
            except Exception:  # noqa: BLE001 — no such WebSocket route
                pass
    missing = sorted(p for p in named if p not in routes)
    assert missing == [], f"README names routes the service does not have: {missing}"
