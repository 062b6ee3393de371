"""The README and the docs/ site: they build, their examples run, and they speak of the software.

- ``mkdocs build --strict`` succeeds (broken links, anchors and pages left out of the nav
  fail it) and the generated CLI reference has every subcommand;
- every ```python block runs, the blocks of one page in order in one namespace, in a
  temporary working directory holding ``examples/``; a block may be skipped only when the
  line before it says ``<!-- no-test: REASON -->``; a block reading ``../shared/data``
  skips when that data is absent;
- every ``pcstream ...`` line of a ```console / ```bash block parses with the real parser,
  and the cheap ones (``info``, ``convert``) that read only the bundled example run;
- README.md is at most 250 lines; no page tells how the project was made;
- every script in examples/ is linked from the README or named in the docs.
"""
from __future__ import annotations

import importlib.util
import re
import shlex
import subprocess
import sys
import types
from pathlib import Path
from typing import NamedTuple

import pytest

from pcstream.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
PROSE = [*PAGES, ROOT / "CHANGELOG.md"]
EXAMPLE = "examples/data/part_scan.laz"
POINT_SUFFIXES = (".las", ".laz", ".ply", ".pcd", ".xyz", ".txt", ".csv", ".npy", ".parquet")
CHEAP = ("info", "convert")
# wording of a work diary, not of software
DIARY = [r"\bsessions?\b", r"\bwork periods?\b", r"\bpreviously\b", r"\bwe tried\b", r"\bstop \d+",
         r"\bearlier run", r"\bin an earlier\b"]
NO_TEST = re.compile(r"<!--\s*no-test:\s*(?P<reason>.*?)\s*-->")
FENCE = re.compile(r"^```(?P<lang>[\w+-]*)\s*$")


class Block(NamedTuple):
    page: Path
    line: int  # 1-based line of the opening fence
    lang: str
    text: str
    skip: str | None  # the no-test reason, if marked


def blocks(page: Path) -> list[Block]:
    """The fenced code blocks of ``page``, each with the no-test reason of the line before it."""
    found: list[Block] = []
    lines = page.read_text(encoding="utf-8").splitlines()
    i = 0
    while i < len(lines):
        match = FENCE.match(lines[i])
        if not match:
            i += 1
            continue
        start, body = i, []
        i += 1
        while i < len(lines) and lines[i].rstrip() != "```":
            body.append(lines[i])
            i += 1
        before = next((line for line in reversed(lines[:start]) if line.strip()), "")
        marker = NO_TEST.search(before)
        found.append(Block(page, start + 1, match["lang"], "\n".join(body) + "\n",
                           marker["reason"] if marker else None))
        i += 1
    return found


def page_id(page: Path) -> str:
    return str(page.relative_to(ROOT))


def command_lines() -> list[tuple[Block, str]]:
    out = []
    for page in PAGES:
        for block in blocks(page):
            if block.lang in ("console", "bash", "sh", "shell"):
                for line in block.text.splitlines():
                    line = line.strip().removeprefix("$ ").strip()
                    if line.startswith("pcstream "):
                        out.append((block, line))
    return out


COMMANDS = command_lines()


def test_pages_found() -> None:
    names = {p.name for p in PAGES}
    assert {"README.md", "index.md", "cli.md", "api.md", "formats.md", "engine.md", "stages.md",
            "evaluation.md", "training.md", "cluster.md", "benchmarks.md"} <= names
    assert COMMANDS, "no pcstream command lines found in the docs"


def test_mkdocs_builds_strictly(tmp_path: Path) -> None:
    if importlib.util.find_spec("mkdocs") is None:
        pytest.skip("mkdocs is not installed (pip install 'mkdocs>=1.6')")
    site = tmp_path / "site"
    done = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(ROOT / "mkdocs.yml"),
                           "-d", str(site)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "WARNING" not in done.stderr, done.stderr
    reference = (site / "cli" / "index.html").read_text(encoding="utf-8")
    assert "cli-reference" not in reference, "the hook left the marker in place"
    _, subcommands = build_parser()
    for name in subcommands:
        assert f'id="pcstream-{name}"' in reference, f"the CLI reference has no section for {name}"
        assert f"usage: pcstream {name}" in reference


def test_cli_reference_hook_lists_every_subcommand() -> None:
    spec = importlib.util.spec_from_file_location("cli_reference_hook", ROOT / "docs" / "hooks" / "cli_reference.py")
    assert spec is not None and spec.loader is not None
    hook = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hook)
    text = hook.on_page_markdown("before\n<!-- cli-reference -->\nafter\n", None, None, None)
    top, subcommands = build_parser()
    assert text.startswith("before\n") and text.endswith("after\n")
    assert "usage: pcstream" in text
    for name, parser in subcommands.items():
        assert f"## pcstream {name}" in text
        assert parser.format_usage().split()[2] == name
    assert hook.on_page_markdown("no marker", None, None, None) == "no marker"


@pytest.mark.parametrize("page", [p for p in PAGES if any(b.lang == "python" for b in blocks(p))], ids=page_id)
def test_python_blocks_run(page: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from pcstream import stages

    (tmp_path / "examples").symlink_to(ROOT / "examples", target_is_directory=True)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(stages, "STAGE_MODULES", dict(stages.STAGE_MODULES))  # a page may register a stage
    name = "pcstream_docs_" + re.sub(r"\W", "_", page_id(page))
    module = types.ModuleType(name)
    monkeypatch.setitem(sys.modules, name, module)  # a page's own stage is importable by that name
    for block in (b for b in blocks(page) if b.lang == "python"):
        where = f"{page_id(page)}:{block.line}"
        if block.skip is not None:
            assert block.skip.strip(), f"{where}: a no-test marker needs a reason"
            continue
        source = block.text
        if "../shared/data" in source:
            if not DATA.is_dir():
                pytest.skip(f"{where} reads ../shared/data, which is missing: {DATA}")
            source = source.replace("../shared/data", str(DATA))
        exec(compile(source, where, "exec"), module.__dict__)  # noqa: S102 - the docs' own examples


@pytest.mark.parametrize(("block", "line"), COMMANDS, ids=[f"{page_id(b.page)}:{b.line}:{line.split()[1]}"
                                                           for b, line in COMMANDS])
def test_command_lines_parse(block: Block, line: str) -> None:
    top, _ = build_parser()
    try:
        top.parse_args(shlex.split(line)[1:])
    except SystemExit as stop:
        pytest.fail(f"{page_id(block.page)}:{block.line}: {line!r} does not parse (exit {stop.code})")


def _runnable(tokens: list[str]) -> bool:
    """A cheap command whose every input is the bundled example (its other files are outputs)."""
    if len(tokens) < 3 or tokens[1] not in CHEAP or any(c in t for t in tokens for c in "*?[]"):
        return False
    files = [t for t in tokens[2:] if not t.startswith("-") and t.lower().endswith(POINT_SUFFIXES)]
    inputs = [t for t in files if (ROOT / t).exists()]
    if not inputs or any(t != EXAMPLE for t in inputs):
        return False
    return tokens[1] != "info" or len(inputs) == len(files)


RUNNABLE = [(b, line) for b, line in COMMANDS if _runnable(shlex.split(line))]


def test_some_command_lines_run() -> None:
    assert {shlex.split(line)[1] for _, line in RUNNABLE} == set(CHEAP)


@pytest.mark.parametrize(("block", "line"), RUNNABLE, ids=[f"{page_id(b.page)}:{b.line}:{line.split()[1]}"
                                                           for b, line in RUNNABLE])
def test_cheap_command_lines_run(block: Block, line: str, tmp_path: Path) -> None:
    tokens = shlex.split(line)
    args = [t if t.startswith("-") or not t.lower().endswith(POINT_SUFFIXES) or (ROOT / t).exists()
            else str(tmp_path / Path(t).name) for t in tokens[1:]]
    done = subprocess.run([sys.executable, "-m", "pcstream", *args, "-q"] if tokens[1] == "convert"
                          else [sys.executable, "-m", "pcstream", *args],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, f"{page_id(block.page)}:{block.line}: {line!r}\n{done.stdout}\n{done.stderr}"
    for arg in args:
        if arg.startswith(str(tmp_path)):
            assert Path(arg).stat().st_size > 0, f"{line!r} wrote no {arg}"


def test_readme_is_a_guide() -> None:
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 250, f"README.md has {len(lines)} lines (at most 250)"
    text = "\n".join(lines)
    assert "make demo" in text and "make test" in text
    assert text.count("![") == 1, "the README has one picture"
    picture = re.search(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert picture is not None and (ROOT / picture[1]).is_file()


@pytest.mark.parametrize("page", [p for p in PROSE if p.exists()], ids=page_id)
def test_no_diary(page: Path) -> None:
    text = page.read_text(encoding="utf-8")
    for pattern in DIARY:
        for match in re.finditer(pattern, text, flags=re.IGNORECASE):
            line = text.count("\n", 0, match.start()) + 1
            pytest.fail(f"{page_id(page)}:{line}: {match[0]!r} tells how the project was made, not what it does")


def test_changelog_exists() -> None:
    assert (ROOT / "CHANGELOG.md").is_file()


def test_readme_links_resolve() -> None:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text):
        if "://" not in target:
            assert (ROOT / target).exists(), f"README.md links to {target}, which does not exist"


@pytest.mark.parametrize("script", sorted(p.name for p in (ROOT / "examples").glob("*.py")))
def test_every_example_is_linked(script: str) -> None:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    docs = "\n".join(p.read_text(encoding="utf-8") for p in PAGES[1:])
    assert f"](examples/{script})" in readme or f"examples/{script}" in docs, \
        f"examples/{script} is linked from neither README.md nor docs/"


def test_python_blocks_type_check(tmp_path: Path) -> None:
    """A user's script made of a page's examples, for each page, is mypy clean against
    pcstream's own types (py.typed), laspy's and Open3D's (one mypy run for all pages)."""
    pytest.importorskip("mypy")
    scripts = []
    for page in (p for p in PAGES if any(b.lang == "python" for b in blocks(p))):
        script = tmp_path / f"{page.stem.lower()}_examples.py"
        script.write_text("\n\n".join(b.text for b in blocks(page) if b.lang == "python"))
        scripts.append(str(script))
    done = subprocess.run([sys.executable, "-m", "mypy", "--ignore-missing-imports", "--no-incremental",
                           "--cache-dir", str(tmp_path / "cache"), *scripts], capture_output=True, text=True)
    assert len(scripts) >= 2 and done.returncode == 0, done.stdout
