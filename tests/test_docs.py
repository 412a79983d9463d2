"""Every ``module.NAME`` the docs (README.md, docs/*.md) name exists.

A reference is a backticked dotted name whose first part is a calm_viz module (``calm_viz.metrics``,
or its last component when that is unique: ``metrics.EVAL_DISCOUNT``, ``worker.Task.stale``) or a
class defined in one (``Scenario.matches``, ``TrainConfig.est_inputs``); the rest must be attributes
(or dataclass fields), the first one defined in that module (not only imported there: a name that
moved is reported). ``calm_viz/X.py``: ``NAME`` says NAME is defined in X too.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
PACKAGE = ROOT / "calm_viz"
FILE_SUFFIXES = {"py", "md", "json", "jsonl", "toml", "safetensors", "html", "csv", "png", "txt"}
MODULES = {".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): p
           for p in PACKAGE.rglob("*.py")}


def _top_level_names(path: Path) -> set[str]:
    out = set()
    for node in ast.parse(path.read_text(encoding="utf-8")).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            out.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            for t in targets:
                out.update(n.id for n in ast.walk(t) if isinstance(n, ast.Name))
    return out


DEFINED = {m: _top_level_names(p) for m, p in MODULES.items()}
SHORT = {}
for _m in sorted(MODULES, key=lambda m: m.startswith("calm_viz.cli.")):  # a library module before a command's
    SHORT.setdefault(_m.rsplit(".", 1)[-1], []).append(_m)
SHORT = {k: [v[0]] if len(v) == 2 and v[1].startswith("calm_viz.cli.") else v for k, v in SHORT.items()}
CLASSES = {}
for _m, _names in DEFINED.items():
    for _n in _names:
        if _n[:1].isupper() and not _n.isupper():
            CLASSES.setdefault(_n, []).append(_m)


def references() -> list[tuple[str, str, str]]:
    """(doc, dotted name, module it starts from, or 'defined:MODULE') of every reference."""
    out = []
    for doc in DOCS:
        text = doc.read_text(encoding="utf-8")
        for token in re.findall(r"`([A-Za-z_]\w*(?:\.[A-Za-z_]\w*)+)`", text):
            parts = token.split(".")
            if parts[-1] in FILE_SUFFIXES:
                continue
            if parts[0] == "calm_viz":
                out.append((doc.name, token, ""))
            elif len(SHORT.get(parts[0], [])) == 1:
                out.append((doc.name, token, SHORT[parts[0]][0]))
            elif len(CLASSES.get(parts[0], [])) == 1:
                out.append((doc.name, token, CLASSES[parts[0]][0]))
        for path, name in re.findall(r"`calm_viz/([\w/]+)\.py`: `([A-Za-z_]\w*)`", text):
            out.append((doc.name, name, "defined:" + "calm_viz." + path.replace("/", ".")))
    return out


def resolve(token: str, start: str) -> bool:
    if start.startswith("defined:"):
        return token in DEFINED.get(start.removeprefix("defined:"), set())
    parts = token.split(".")
    if start:
        module = start
        parts = parts if parts[0] != start.rsplit(".", 1)[-1] else parts[1:]  # Class.attr or module.NAME
    else:
        i = max(k for k in range(1, len(parts) + 1) if ".".join(parts[:k]) in MODULES)
        module, parts = ".".join(parts[:i]), parts[i:]
    if parts and parts[0] not in DEFINED[module]:  # defined there, not only imported
        return False
    obj = importlib.import_module(module)
    for name in parts:
        if obj is None:
            return False
        fields = {f.name for f in dataclasses.fields(obj)} if dataclasses.is_dataclass(obj) else set()
        obj = getattr(obj, name, None) if name not in fields else getattr(obj, name, True)
    return obj is not None


def test_the_reference_finder_sees_each_kind():
    refs = {(name, start) for _, name, start in references()}
    assert ("metrics.EVAL_DISCOUNT", "calm_viz.metrics") in refs
    assert ("worker.Task.stale", "calm_viz.app.worker") in refs
    assert ("Scenario.matches", "calm_viz.scenarios") in refs
    assert resolve("sweep.load_results", "calm_viz.sweep") and not resolve("sweep.run_tasks", "calm_viz.sweep")
    assert not resolve("scenarios.PAPER_RESULTS", "calm_viz.scenarios")  # defined in presets
    assert not resolve("TrainConfig", "defined:calm_viz.train")  # imported there, defined in config
    assert resolve("TrainConfig", "defined:calm_viz.config")


@pytest.mark.parametrize("doc, token, start", references(), ids=lambda v: str(v))
def test_every_name_the_docs_give_exists(doc, token, start):
    assert resolve(token, start), f"{doc} names `{token}`, which does not exist"
