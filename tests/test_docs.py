"""The documentation is tested: every code block of README.md and docs/*.md runs.

Blocks run in order (README.md first, then docs/*.md by name) in one temporary copy of the
clone (with numba's cache of the compiled kernels), so that they cannot dirty it: a block may
use what an earlier one wrote. Each block
runs with the test's Python environment first on PATH and the copy first on PYTHONPATH,
from the copy's root; ``127.0.0.1:7447`` is replaced by a free port. A block fails the test
if it exits non-zero or takes longer than its time limit, or if it changed a tracked file
or wrote new files outside ``out/`` other than where it says (a path it names, such as
``asvnav fleet keys init fleet``): documented commands write under ``out/`` or where the
user says, never over tracked files.

Fence languages: ``bash``/``sh`` blocks run in bash (``-e -o pipefail``), ``python`` blocks
in Python, ``json`` blocks must parse, ``text`` blocks are displays (a tree, a signature
list) and do not run. A fence without a language fails the test. Markers, on the line
before the fence (visible in the Markdown source):

- ``<!-- doc-test: skip (reason) -->``: never run (several hosts, an install from PyPI);
- ``<!-- doc-test: slow (reason) -->``: runs only in the slow test (``-m slow``);
- ``<!-- doc-test: expect (regex) -->``: the block's output (stdout and stderr) must match
  the regex (``re.search``, multiline); one marker line per regex, any number of them, and
  with a skip or slow marker too. An exit code of 0 alone says little of what a command did.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MARKER_RE = re.compile(r"<!--\s*doc-test:\s*(skip|slow|expect)\s*\((.+?)\)\s*-->")
FENCE_RE = re.compile(r"^(\s*)```\s*([A-Za-z0-9_+-]*)\s*$")
RUN_LANGS = {"bash": "bash", "sh": "bash", "shell": "bash", "python": "python"}
DATA_LANGS = {"json", "text"}
BLOCK_TIMEOUT = 300.0
SLOW_BLOCK_TIMEOUT = 3600.0


@dataclass
class Block:
    """One fenced code block of a Markdown file."""

    path: str  # relative to the clone
    line: int  # 1-based line of the opening fence
    lang: str
    text: str
    marker: str | None = None  # "skip" | "slow" | None
    reason: str = ""
    expect: tuple[str, ...] = ()  # regexes the output must match

    def where(self) -> str:
        return f"{self.path}:{self.line}"


def parse_blocks(path: str, text: str) -> list[Block]:
    """The fenced blocks of a Markdown text, with their doc-test markers."""
    lines = text.splitlines()
    blocks: list[Block] = []
    i = 0
    while i < len(lines):
        m = FENCE_RE.match(lines[i])
        if not m:
            i += 1
            continue
        indent, lang = m.group(1), m.group(2)
        start = i
        body: list[str] = []
        i += 1
        while i < len(lines) and lines[i].strip() != "```":
            body.append(lines[i][len(indent):] if lines[i].startswith(indent) else lines[i])
            i += 1
        if i >= len(lines):
            raise AssertionError(f"{path}:{start + 1}: code fence never closed")
        marker = reason = None
        expect: list[str] = []
        k = start - 1
        while k >= 0 and not lines[k].strip():
            k -= 1
        while k >= 0 and (mm := MARKER_RE.search(lines[k])):  # the marker lines above it
            if mm.group(1) == "expect":
                expect.insert(0, mm.group(2).strip())
            elif marker is None:
                marker, reason = mm.group(1), mm.group(2).strip()
            k -= 1
        blocks.append(Block(path, start + 1, lang, "\n".join(body) + "\n", marker,
                            reason or "", tuple(expect)))
        i += 1
    return blocks


def doc_files(root: Path) -> list[Path]:
    return [root / "README.md", *sorted((root / "docs").glob("*.md"))]


def all_blocks(root: Path) -> list[Block]:
    out = []
    for p in doc_files(root):
        out += parse_blocks(str(p.relative_to(root)), p.read_text())
    return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def copy_clone(dest: Path) -> Path:
    """Copy the clone's files (tracked and untracked, not ignored) to `dest`; commit them
    in a fresh git repository there, so that `git status` shows what the blocks change."""
    listed = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT,
                            capture_output=True, check=True).stdout.decode().split("\0")
    for rel in filter(None, listed):
        src = ROOT / rel
        if not src.is_file() and not src.is_symlink():
            continue  # deleted in the work tree
        dst = dest / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dst, follow_symlinks=False)
    shutil.copy2(ROOT / ".gitignore", dest / ".gitignore")
    copy_jit_cache(dest)
    git = ["git", "-c", "user.name=doc-test", "-c", "user.email=doc-test@localhost"]
    subprocess.run([*git, "init", "-q"], cwd=dest, check=True)
    subprocess.run([*git, "add", "-A"], cwd=dest, check=True)
    subprocess.run([*git, "commit", "-q", "-m", "snapshot"], cwd=dest, check=True)
    return dest


def copy_jit_cache(dest: Path) -> int:
    """Copy numba's on-disk cache of the clone's kernels (asvnav/**/__pycache__/*.nbi|nbc,
    ignored build products like .pyc) to `dest`; returns how many files. Valid there because
    copy2 keeps the sources' mtimes, which numba's index checks: the blocks run the same
    code without compiling it again in every process (cold, `asvnav demo` compiles the
    kernels in each of its 8 processes at once: about 30 s more on 2 cores). The suite's
    other tests compile them cold first; with none cached yet, the blocks compile."""
    n = 0
    for src in (ROOT / "asvnav").glob("**/__pycache__/*.nb[ic]"):
        dst = dest / src.relative_to(ROOT)
        if not (dst.parent.parent / (src.name.split(".")[0] + ".py")).is_file():
            continue  # a cache of a module the clone does not have
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dst)
        n += 1
    return n


def block_env(clone: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["PYTHONPATH"] = str(clone)
    env.pop("VIRTUAL_ENV", None)
    env["MPLBACKEND"] = "Agg"
    return env


def run_block(block: Block, clone: Path, port: int, timeout: float) -> None:
    """Run one block in `clone`; raise AssertionError saying where and why it failed."""
    text = block.text.replace("127.0.0.1:7447", f"127.0.0.1:{port}")
    script = clone / ".doc-test-block"
    script.write_text(text)
    argv = (["bash", "-e", "-o", "pipefail", str(script)] if RUN_LANGS[block.lang] == "bash"
            else [sys.executable, str(script)])
    log = clone / ".doc-test-output"
    with open(log, "wb") as fh:  # a file, not a pipe: background children may keep it open
        proc = subprocess.Popen(argv, cwd=clone, env=block_env(clone), stdout=fh,
                                stderr=subprocess.STDOUT, start_new_session=True)
    try:
        rc: int | None = proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        rc = None
    finally:
        try:  # whatever the block left running (background vessels) goes too
            os.killpg(proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        proc.wait()
        script.unlink(missing_ok=True)
    out = log.read_bytes()
    log.unlink()
    if rc != 0:
        why = f"timed out after {timeout:g} s" if rc is None else f"exit code {rc}"
        tail = "\n".join(out.decode(errors="replace").splitlines()[-40:])
        raise AssertionError(f"{block.where()}: the {block.lang} block failed ({why}):\n"
                             f"{block.text}\n--- output (tail) ---\n{tail}")
    shown = out.decode(errors="replace")
    missing = [rx for rx in block.expect if not re.search(rx, shown, re.MULTILINE)]
    if missing:
        tail = "\n".join(shown.splitlines()[-40:])
        raise AssertionError(f"{block.where()}: the {block.lang} block's output does not "
                             f"match {missing}:\n{block.text}\n--- output (tail) ---\n{tail}")


def check_block_kind(block: Block) -> str | None:
    """Why `block` is not acceptable as written, or None."""
    if block.marker is not None:
        return None if block.reason else f"{block.where()}: a {block.marker} marker needs " \
                                           "a reason in parentheses"
    if block.lang in RUN_LANGS or block.lang in DATA_LANGS:
        return None
    return (f"{block.where()}: fence language {block.lang or '(none)'!r}: use bash or python "
            "(runs), text (a display) or json, or mark it <!-- doc-test: skip (reason) -->")


def git_status(clone: Path) -> set[str]:
    """`git status --porcelain --ignored` lines of the copy."""
    return set(subprocess.run(["git", "status", "--porcelain", "--ignored", "-uall"],
                              cwd=clone, capture_output=True, text=True,
                              check=True).stdout.splitlines())


ALLOWED_NEW = re.compile(r"^(\?\?|!!) (out/|.*__pycache__/|\.hypothesis/|.*\.pyc$)")


def changes_not_asked_for(block: Block, before: set[str], after: set[str]) -> list[str]:
    """What `block` changed that it may not: any tracked file, and new files outside out/
    except where the block names the place (its first path component is in its text)."""
    bad = []
    for line in sorted(after - before):
        if ALLOWED_NEW.match(line):
            continue
        path = line[3:]
        if line[:2] in ("??", "!!") and path.split("/")[0] in block.text:
            continue  # where the user says, e.g. `asvnav fleet keys init fleet`
        bad.append(line)
    return bad


def run_docs(clone: Path, include_slow: bool) -> list[str]:
    """Run every runnable block in order; returns the failures (empty: all ran)."""
    failures = []
    port = free_port()
    for block in all_blocks(clone):
        problem = check_block_kind(block)
        if problem:
            failures.append(problem)
            continue
        if block.marker == "skip" or (block.marker == "slow" and not include_slow):
            continue
        if block.lang == "json":
            try:
                json.loads(block.text)
            except ValueError as exc:
                failures.append(f"{block.where()}: json block does not parse: {exc}")
            continue
        if block.lang == "text":
            continue
        before = git_status(clone)
        try:
            run_block(block, clone, port,
                      SLOW_BLOCK_TIMEOUT if block.marker == "slow" else BLOCK_TIMEOUT)
        except AssertionError as exc:
            failures.append(str(exc))
        dirty = changes_not_asked_for(block, before, git_status(clone))
        if dirty:
            failures.append(f"{block.where()}: the block changed the clone outside out/ "
                            "(and not where it says):\n" + "\n".join(dirty))
    return failures


# ---------------------------------------------------------------------------------- tests

def test_every_block_is_runnable_or_marked():
    problems = [p for b in all_blocks(ROOT) if (p := check_block_kind(b))]
    assert not problems, "\n".join(problems)
    assert any(b.marker == "skip" for b in all_blocks(ROOT))  # the markers are in use


def test_parser_and_runner_catch_a_broken_unmarked_block(tmp_path):
    md = ("# t\n\n```bash\ntrue\n```\n\n<!-- doc-test: skip (needs three hosts) -->\n"
          "```bash\nexit 3\n```\n\n```bash\necho broken; exit 4\n```\n\n```\nno language\n```\n")
    blocks = parse_blocks("x.md", md)
    assert [(b.line, b.lang, b.marker) for b in blocks] == [
        (3, "bash", None), (8, "bash", "skip"), (12, "bash", None), (16, "", None)]
    assert blocks[1].reason == "needs three hosts"
    run_block(blocks[0], tmp_path, free_port(), 30)
    with pytest.raises(AssertionError, match=r"x\.md:12: the bash block failed \(exit code 4"):
        run_block(blocks[2], tmp_path, free_port(), 30)
    assert check_block_kind(blocks[3]) and not check_block_kind(blocks[1])


def test_expect_markers_check_the_output(tmp_path):
    """Expect markers (one regex per line, over a skip marker or not) must all match."""
    md = ("<!-- doc-test: expect (^hello \\d+$) -->\n<!-- doc-test: expect (wrote out/) -->\n"
          "```bash\necho hello 42; echo wrote out/x >&2\n```\n\n"
          "<!-- doc-test: expect (nothing) -->\n<!-- doc-test: skip (a reason) -->\n"
          "```bash\ntrue\n```\n")
    ok, skipped = parse_blocks("x.md", md)
    assert ok.expect == (r"^hello \d+$", "wrote out/") and ok.marker is None
    assert skipped.marker == "skip" and skipped.expect == ("nothing",)
    run_block(ok, tmp_path, free_port(), 30)
    with pytest.raises(AssertionError, match=r"x\.md:8: the bash block's output does not "
                       r"match \['nothing'\]"):
        run_block(Block("x.md", 8, "bash", "echo something\n", expect=("nothing",)),
                  tmp_path, free_port(), 30)


def test_docs_run(tmp_path):
    """Every block not marked slow or skip runs, from a copy of the clone."""
    failures = run_docs(copy_clone(tmp_path / "clone"), include_slow=False)
    assert not failures, "\n\n".join(failures)


@pytest.mark.slow
def test_docs_run_with_the_slow_blocks(tmp_path):
    """The slow blocks too (long evaluations, the experiments, the benchmarks)."""
    failures = run_docs(copy_clone(tmp_path / "clone"), include_slow=True)
    assert not failures, "\n\n".join(failures)


def test_changes_outside_out_are_caught():
    b = Block("x.md", 1, "bash", "asvnav fleet keys init fleet\n")
    before = {"?? out/a.json"}
    assert changes_not_asked_for(b, before, before | {"?? out/b.json", "?? fleet/ca.pem"}) == []
    assert changes_not_asked_for(b, before, before | {" M README.md", "?? results.json"}) == [
        " M README.md", "?? results.json"]
