"""Every repository path the docs and docstrings name exists.

Read: every Markdown file of the repository (backticked or not) and, in every Python file, its
docstrings and comments (not the strings its code uses: code is tested by running it).  A path is
a word that starts with a top-level folder of the repository followed by a slash (ROOTS:
`common/config.py`, `evaluation/ood/`, `replay/client.py: BatchIterator`), not preceded by a
letter, a dot or a slash (so `RUN_DIR/eval/history.csv`, `run_dir/status/...`, `rpf.common.x`
and URLs are not read as one).  It holds when it exists, or when it names a module's attribute
(`evaluation/fingerprint.REL_TOL`, `policy/rules.choose_action`: the module exists and binds the
name at its top level).  A placeholder or glob (`<`, `*`, `{`) is checked up to the folder
before it (`highway/data/*.net.xml`: `highway/data/` exists).

Not paths of the repository although written with a room's word: the Zenoh key expressions
(`replay/insert`, `learner/weights/<i>`: taken from wire/keys.py's `Keys`), and IGNORED, a short
list: a run directory's own folders that share a room's name (`replay/snapshot.bin`,
`replay/wal/`) and the outputs a script writes only when it runs.  Files are listed by git
(tracked, or new and not ignored), so .venv and build outputs are never read.  A failure lists
each "file:line names missing path".
"""
from __future__ import annotations

import ast
import io
import re
import subprocess
import tokenize
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROOTS = ("common", "policy", "wire", "highway", "actors", "evaluation", "replay", "learner", "deploy",
         "bench", "results", "docs", "tests", "examples", ".ci")
# A path: a root, a slash, then path characters (placeholders and globs included, checked below).
PATH = re.compile(r"(?<![\w./\-])((?:" + "|".join(re.escape(r) for r in ROOTS) + r")/[\w./\-<>*{}]*)")
# Paths that are not the repository's but are written with a room's word: each, and all under it.
IGNORED = (
    "replay/snapshot.bin",            # a run directory's replay snapshot (common/run_dir.py)
    "replay/wal/",                    # a run directory's write-ahead log (common/run_dir.py)
    "results/ood_over_training/",     # results/ood_over_training.py's output, written when it runs
    "results/ablation",               # results/ablation_table.py's --copy-to example, written when it runs
)


def _key_expressions() -> tuple[str, ...]:
    """Zenoh key expressions without the namespace (`replay/insert`, `learner/weights/<i>`: wire/keys.py)."""
    from rpf.wire.keys import Keys
    keys, out = Keys("ns"), set()
    for name in dir(Keys):
        attr = getattr(Keys, name)
        if isinstance(attr, property):
            out.add(getattr(keys, name))
        elif callable(attr) and not name.startswith("_"):
            try:
                out.add(attr(keys, 1))
            except (TypeError, ValueError):
                out.add(attr(keys, "x"))
    return tuple(sorted({"/".join(k.split("/")[1:3]) for k in out}))


KEY_EXPRESSIONS = _key_expressions()
PLACEHOLDER = re.compile(r"[<*{]")
EXTENSIONS = {"py", "md", "yml", "yaml", "toml", "sh", "conf", "csv", "json", "txt", "xml", "pt", "png", "svg",
              "pdf", "cfg", "ini", "bin", "log", "npz", "gz", "mp4", "gif", "html", "ipynb"}


def repository_files() -> list[Path]:
    out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"],
                         cwd=REPO, capture_output=True, text=True, check=True).stdout
    return sorted({REPO / p for p in out.split("\0") if p and (REPO / p).is_file()})


def python_prose(text: str) -> list[tuple[int, str]]:
    """(line, text) of every comment and every line of every docstring in Python source."""
    lines = text.splitlines()
    out = []
    try:
        for tok in tokenize.generate_tokens(io.StringIO(text).readline):
            if tok.type == tokenize.COMMENT:
                out.append((tok.start[0], tok.string))
    except (tokenize.TokenError, SyntaxError):
        pass
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
                    and isinstance(body[0].value.value, str):
                doc = body[0].value
                out += [(n, lines[n - 1]) for n in range(doc.lineno, doc.end_lineno + 1)]
    return out


def _trim(path: str) -> str:
    """A path as written in prose, without the sentence's punctuation after it."""
    return path.rstrip(".,;:)")


def path_exists(path: str) -> bool:
    path = _trim(path)
    if any(path == base or path.startswith(base + "/")
           for base in (*(i.rstrip("/") for i in IGNORED), *KEY_EXPRESSIONS)):
        return True
    m = PLACEHOLDER.search(path)
    if m:                                         # check the folder before the placeholder
        path = path[:m.start()].rsplit("/", 1)[0] + "/"
    if (REPO / path).exists():
        return True
    # `room/module.attr` (`evaluation/fingerprint.REL_TOL`, `actors/core.Actor.update`)
    folder, _, name = path.rpartition("/")
    stem, _, attr = name.partition(".")
    module = REPO / folder / f"{stem}.py"
    name = attr.split(".")[0]
    return bool(name) and name not in EXTENSIONS and module.is_file() and name in top_level_names(module)


def top_level_names(path: Path) -> set[str]:
    """The names a module binds at its top level: functions, classes, assignments, imports."""
    names = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign, ast.AugAssign)):
            for target in node.targets if isinstance(node, ast.Assign) else [node.target]:
                names |= {n.id for n in ast.walk(target) if isinstance(n, ast.Name)}
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names |= {(a.asname or a.name).split(".")[0] for a in node.names}
    return names


def named_paths(path: Path) -> list[tuple[int, str]]:
    """(line, path) of every repository path the file's prose names."""
    text = path.read_text(errors="replace")
    if path.suffix == ".md":
        prose = list(enumerate(text.splitlines(), 1))
    elif path.suffix == ".py":
        prose = python_prose(text)
    else:
        return []
    return [(line, _trim(m)) for line, chunk in prose for m in PATH.findall(chunk)]


def missing_paths(files: list[Path]) -> list[str]:
    return [f"{f.relative_to(REPO) if f.is_relative_to(REPO) else f}:{line} names missing {p}"
            for f in files for line, p in named_paths(f) if not path_exists(p)]


def test_every_path_the_docs_and_docstrings_name_exists():
    missing = missing_paths([f for f in repository_files() if f.suffix in (".md", ".py")])
    assert not missing, "paths named that are not in the repository:\n" + "\n".join(missing)


def test_the_checker_reads_prose_not_code(tmp_path):
    src = tmp_path / "x.py"
    src.write_text('"""See common/config.py and common/nowhere.py."""\n'
                   'X = "common/also_nowhere.py"   # but learner/gone.py, `RUN_DIR/eval/x.csv`\n'
                   'def f():\n    """policy/rules.choose_action, highway/data/*.net.xml, replay/wal/."""\n')
    assert named_paths(src) == [(2, "learner/gone.py"), (1, "common/config.py"), (1, "common/nowhere.py"),
                                (4, "policy/rules.choose_action"), (4, "highway/data/*.net.xml"),
                                (4, "replay/wal/")]
    assert [p for _, p in named_paths(src) if not path_exists(p)] == ["learner/gone.py", "common/nowhere.py"]
    assert not path_exists("policy/rules.no_such_name") and not path_exists("policy/rules.py.bak")
    assert path_exists("learner/weights/<i>") and path_exists("replay/insert")     # Zenoh keys
    assert not path_exists("replay/inserts.py") and not path_exists("results/ablation_tables.py")
    md = tmp_path / "x.md"
    md.write_text("plain common/gone.md and `wire/keys.py`, evaluation/ood/ and run_dir/replay/x.bin.\n")
    assert named_paths(md) == [(1, "common/gone.md"), (1, "wire/keys.py"), (1, "evaluation/ood/")]
    assert missing_paths([md]) == [f"{md}:1 names missing common/gone.md"]
