"""Rooms are roles: which top-level folder may import which, and acting needs no torch.

    common/      process plumbing (config, cli, logs, shutdown, run dirs, metrics' names, the
                 checkpoint file format); imports no room
    policy/      the decision, once: layout, acting network, legal actions, uncertainty, the
                 threshold and its calibration, the action rules; common/ only, and neither torch
                 nor Zenoh
    wire/        what crosses between processes: messages, fields, keys, transport, batches,
                 shards, audit; common/ and policy/ only
    highway/     the Gymnasium env and its SUMO world: common/ and policy/ (usable without the system)
    actors/      what an actor process is (the interfaces, the episode loop, the policy actor, the
                 worker): common/, policy/, wire/, highway/ and replay's public client only
    evaluation/  test episodes, OOD cases, figures: common/, policy/, highway/ and the actors'
                 episode loop, interfaces and policy actor (evaluation is an actor without an adder);
                 never the wire
    replay/      the replay service and its clients: common/, policy/, wire/
    learner/     the update: common/, policy/, wire/ and replay's public client
    deploy/      starts the roles together: anything
Checked on the source (every import statement, also those inside functions) and by
importing the acting modules in a fresh interpreter.
"""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from eval_helpers import new_agent, save_run_checkpoint

REPO = Path(__file__).resolve().parents[1]
ROOMS = ("common", "policy", "wire", "highway", "actors", "evaluation", "replay", "learner", "deploy")
ALLOWED = {
    "common": {"common"},
    "policy": {"common", "policy"},
    "wire": {"common", "policy", "wire"},
    "highway": {"common", "policy", "highway"},
    "actors": {"common", "policy", "wire", "highway", "actors", "replay.client", "replay.adder"},
    "evaluation": {"common", "policy", "highway", "actors.core", "actors.environment_loop", "actors.policy_actor",
                   "evaluation"},
    "replay": {"common", "policy", "wire", "replay"},
    "learner": {"common", "policy", "wire", "learner", "replay.client"},
    "deploy": set(ROOMS),
}
# third-party packages a room never imports, at any depth of its source
FORBIDDEN_PACKAGES = {"policy": {"torch", "zenoh"}, "highway": {"zenoh"}, "evaluation": {"zenoh"},
                      "common": {"zenoh"}}


def _rpf_imports(path: Path) -> list[tuple[int, str]]:
    """(line, 'room.module') of every `rpf.*` import in a file."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        for name in names:
            if name.startswith("rpf."):
                out.append((node.lineno, name[4:]))
    return out


def _allowed(target: str, room: str) -> bool:
    return any(target == a or target.startswith(a + ".") for a in ALLOWED[room])


@pytest.mark.parametrize("room", ROOMS)
def test_each_room_imports_only_what_its_role_may(room):
    bad = []
    for path in sorted((REPO / room).rglob("*.py")):
        seen = {}
        for line, target in _rpf_imports(path):
            # `from rpf.replay import client` names rpf.replay and rpf.replay.client: judge the longest
            seen.setdefault(line, []).append(target)
        for line, targets in seen.items():
            if not any(_allowed(t, room) for t in targets):
                bad.append(f"{path.relative_to(REPO)}:{line} imports rpf.{max(targets, key=len)}")
    assert not bad, "imports across role boundaries:\n" + "\n".join(bad)


def _top_level_imports(path: Path) -> list[tuple[int, str]]:
    """(line, top-level package) of every absolute import in a file, also inside functions."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name.split(".")[0]) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.lineno, node.module.split(".")[0]))
    return out


@pytest.mark.parametrize("room", sorted(FORBIDDEN_PACKAGES))
def test_rooms_import_no_forbidden_package(room):
    bad = [f"{path.relative_to(REPO)}:{line} imports {pkg}"
           for path in sorted((REPO / room).rglob("*.py"))
           for line, pkg in _top_level_imports(path) if pkg in FORBIDDEN_PACKAGES[room]]
    assert not bad, "\n".join(bad)


def test_the_checker_sees_a_forbidden_import(tmp_path):
    p = tmp_path / "x.py"
    p.write_text("def f():\n    from rpf.learner.agent import EnsembleAgent\n")
    assert _rpf_imports(p) == [(2, "learner.agent"), (2, "learner.agent.EnsembleAgent")]
    assert not _allowed("learner.agent", "actors") and _allowed("replay.client", "actors")
    assert not _allowed("actors.actor_worker", "evaluation") and _allowed("actors.policy_actor", "evaluation")
    assert not _allowed("actors.environment_loop", "highway")
    assert not _allowed("wire.messages", "evaluation") and not _allowed("wire.transport", "highway")
    assert not _allowed("actors.core", "policy") and _allowed("policy.rules", "wire")
    assert ("torch" in {p for _, p in _top_level_imports(REPO / "learner" / "network.py")})


ACTING_MODULES = ["rpf.actors.actor_worker", "rpf.evaluation.main", "rpf.evaluation.watch",
                  "rpf.evaluation.evaluator", "rpf.evaluation.summaries", "rpf.evaluation.outputs",
                  "rpf.evaluation.ood.suite", "rpf.evaluation.ood.bench", "rpf.evaluation.eval_metrics",
                  "rpf.evaluation.fingerprint", "rpf.evaluation.sumo_driver",
                  "rpf.actors.environment_loop", "rpf.actors.policy_actor", "rpf.highway.env",
                  "rpf.common.checkpoint_file",
                  *sorted(f"rpf.policy.{m.stem}" for m in (REPO / "policy").glob("*.py") if m.stem != "__init__")]


def _fresh(code: str) -> str:
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == 0, r.stderr
    return r.stdout


def test_acting_and_evaluation_import_no_torch():
    out = _fresh(f"import sys\nfor m in {ACTING_MODULES!r}: __import__(m)\n"
                 "print(sorted(m for m in sys.modules if m == 'torch' or m.startswith('rpf.learner')))")
    assert out.strip() == "[]"



def test_evaluation_and_the_policy_import_no_wire():
    mods = [m for m in ACTING_MODULES if m.startswith(("rpf.evaluation", "rpf.policy", "rpf.highway"))]
    out = _fresh(f"import sys\nfor m in {mods!r}: __import__(m)\n"
                 "print(sorted(m for m in sys.modules if m == 'zenoh' or m.startswith('rpf.wire')))")
    assert out.strip() == "[]"

def test_reading_a_checkpoint_builds_no_learner(tmp_path):
    path = save_run_checkpoint(tmp_path, new_agent("rpf", seed=3), 50_000)
    out = _fresh("import sys\nfrom rpf.policy.acting_checkpoint import read_acting_checkpoint\n"
                 f"ck = read_acting_checkpoint({str(path)!r})\n"
                 "print(ck.algo, ck.k, ck.beta, ck.transitions, "
                 "sorted(m for m in sys.modules if m.startswith('rpf.learner') or m == 'numba'))")
    assert out.split() == ["rpf", "10", "50.0", "50000", "[]"]


def test_no_module_name_shadows_another_or_the_standard_library():
    """A module's name says what it is once: no two modules of the repository share one, and none
    is a standard-library name (an `import x` or a traceback then names one thing)."""
    seen: dict[str, list[str]] = {}
    for folder in (*ROOMS, "bench", "results", "examples"):
        for path in sorted((REPO / folder).rglob("*.py")):
            if path.stem != "__init__":
                seen.setdefault(path.stem, []).append(str(path.relative_to(REPO)))
    twice = {n: ps for n, ps in seen.items() if len(ps) > 1}
    stdlib = sorted(n for n in seen if n in sys.stdlib_module_names)
    assert not twice and not stdlib, f"shared names {twice}, standard-library names {stdlib}"
