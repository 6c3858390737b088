"""bench/: every bench answers --help, and no bench imports another (docs/benchmarks.md).

A bench is a bench/*.py run as a script (it has an `if __name__ == "__main__":` block); the rest
of bench/ are the helpers the benches share (replay_bench_kit.py, system_bench_kit.py), which have
none.  --help must print the bench's usage and exit 0 at once, before any work (no service, run or
measurement started); each takes its imports' time, 0.1-3 s here.  A bench reuses another's code
through a helper, or runs it as a process (bench_replay.py runs bench_shm.py and replay_cost.py):
never by importing it, so a bench's module-level code and argument parsing belong to it alone.
"""
from __future__ import annotations

import ast
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"


def _has_main_block(tree: ast.Module) -> bool:
    for node in tree.body:
        if isinstance(node, ast.If) and isinstance(node.test, ast.Compare):
            names = [n.id for n in ast.walk(node.test) if isinstance(n, ast.Name)]
            consts = [n.value for n in ast.walk(node.test) if isinstance(n, ast.Constant)]
            if "__name__" in names and "__main__" in consts:
                return True
    return False


TREES = {p.stem: ast.parse(p.read_text(), str(p)) for p in sorted(BENCH.glob("*.py"))}
BENCHES = sorted(name for name, tree in TREES.items() if _has_main_block(tree))


def _imported(tree: ast.Module) -> set[str]:
    """Top-level names of every absolute import anywhere in the module (functions included)."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
    return out


def test_bench_holds_benches_and_helpers_apart():
    assert len(BENCHES) >= 10, BENCHES
    helpers = sorted(set(TREES) - set(BENCHES))
    assert helpers, "the benches' shared code lives in helper modules (no __main__ block)"
    for name in helpers:
        doc = ast.get_docstring(TREES[name]) or ""
        assert "not a bench" in doc, f"bench/{name}.py: a helper says so in its docstring"


@pytest.mark.parametrize("name", sorted(TREES))
def test_no_bench_file_imports_a_bench(name):
    """Benches and helpers alike import helpers only; a bench is run, as bench_replay runs bench_shm."""
    imports_benches = sorted(_imported(TREES[name]) & set(BENCHES))
    assert not imports_benches, f"bench/{name}.py imports the bench(es) {imports_benches}"


def _help(name: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(BENCH / f"{name}.py"), "--help"], cwd=BENCH.parent,
                          capture_output=True, text=True, timeout=120)


def test_every_bench_answers_help_at_once():
    """Run side by side (each is mostly its imports); a bench that started work would time out."""
    with ThreadPoolExecutor(max_workers=4) as pool:
        results = dict(zip(BENCHES, pool.map(_help, BENCHES)))
    for name, r in results.items():
        assert r.returncode == 0, f"bench/{name}.py --help exited {r.returncode}:\n{r.stderr[-2000:]}"
        assert "usage:" in r.stdout.lower(), f"bench/{name}.py --help printed no usage:\n{r.stdout[-2000:]}"
        assert f"{name}" in r.stdout, f"bench/{name}.py --help does not name itself:\n{r.stdout[:500]}"
