"""Numpydoc docstrings on the public API of the numerical cores (CONTRIBUTING, "Docstrings").

Every public function, class and public method defined in the modules below has a docstring
with a ``Parameters`` section naming each of its parameters (one entry per name, a description
under it) and, where it returns a value, a ``Returns`` (or ``Yields``) section. A small parser of
the numpydoc layout (section title underlined with dashes; ``name : type`` entries at the
section's indentation) is enough; it is tested here too, so the check cannot pass vacuously.
"""

from __future__ import annotations

import ast
import importlib
import inspect
import re
import textwrap

import pytest

MODULES = [
    "services.identification.oe", "services.identification.dataset", "services.identification.etfe",
    "services.identification.quality", "services.identification.order", "services.identification.recording",
    "services.metrics.indicators", "services.road.tracks", "services.vehicle.model", "services.driver.model",
    "services.assistance.synthesis",
]

_TITLE = re.compile(r"^([A-Z][A-Za-z ]+)\n-{3,}\s*$", re.M)


def sections(doc: str) -> dict[str, list[str]]:
    """Section title -> its lines (dedented), from a numpydoc docstring."""
    doc = inspect.cleandoc(doc or "")
    out: dict[str, list[str]] = {}
    marks = list(_TITLE.finditer(doc))
    for i, m in enumerate(marks):
        end = marks[i + 1].start() if i + 1 < len(marks) else len(doc)
        out[m.group(1).strip()] = textwrap.dedent(doc[m.end():end]).strip("\n").splitlines()
    return out


def entries(lines: list[str]) -> dict[str, bool]:
    """Entry names of a Parameters-like section -> whether a description follows (indented)."""
    out: dict[str, bool] = {}
    names: list[str] = []
    for ln in lines:
        if not ln.strip():
            continue
        if not ln[0].isspace():
            names = [n.strip() for n in ln.split(" : ")[0].split(",")]
            for n in names:
                out[n.lstrip("*")] = False
        else:
            for n in names:
                out[n.lstrip("*")] = True
    return out


def _returns_value(fn) -> bool:
    try:
        src = textwrap.dedent(inspect.getsource(fn))
    except (OSError, TypeError):
        return False
    tree = ast.parse(src).body[0]
    if isinstance(tree, ast.ClassDef):
        return False
    ann = tree.returns
    if ann is not None:
        return not (isinstance(ann, ast.Constant) and ann.value is None)

    def own(node):   # nodes of this function, not of nested functions
        for ch in ast.iter_child_nodes(node):
            if isinstance(ch, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda, ast.ClassDef)):
                continue
            yield ch
            yield from own(ch)

    return any(isinstance(n, (ast.Return,)) and n.value is not None or isinstance(n, (ast.Yield, ast.YieldFrom))
               for n in own(tree))


def _params(fn) -> list[str]:
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):
        return []
    return [n for n in sig.parameters if n not in ("self", "cls")]


def problems(obj, name: str) -> list[str]:
    doc = inspect.getdoc(obj) if not inspect.isclass(obj) else obj.__doc__
    if not doc:
        return [f"{name}: no docstring"]
    sec = sections(doc)
    out = []
    target = obj
    if inspect.isclass(obj):
        target = obj.__init__ if "__init__" in vars(obj) or hasattr(obj, "__dataclass_fields__") else None
    params = _params(target) if target is not None else []
    if params:
        got = entries(sec.get("Parameters", []) + sec.get("Other Parameters", []))
        if "Parameters" not in sec:
            out.append(f"{name}: no Parameters section for {params}")
        else:
            missing = [p for p in params if p not in got]
            bare = [p for p in params if p in got and not got[p]]
            extra = [p for p in got if p not in params and not any(p == q.lstrip("*") for q in params)]
            if missing:
                out.append(f"{name}: Parameters lacks {missing}")
            if bare:
                out.append(f"{name}: Parameters entries without a description {bare}")
            if extra:
                out.append(f"{name}: Parameters names what the signature does not have {extra}")
    if not inspect.isclass(obj) and _returns_value(obj) and not ({"Returns", "Yields"} & set(sec)):
        out.append(f"{name}: returns a value but has no Returns section")
    return out


def public_api(modname: str):
    mod = importlib.import_module(modname)
    names = getattr(mod, "__all__", None) or [n for n in vars(mod) if not n.startswith("_")]
    for n in names:
        obj = getattr(mod, n)
        if not (inspect.isfunction(obj) or inspect.isclass(obj)) or obj.__module__ != modname:
            continue
        yield f"{modname}.{n}", obj
        if inspect.isclass(obj):
            for mn, m in vars(obj).items():
                if mn.startswith("_") or not inspect.isfunction(m):
                    continue
                yield f"{modname}.{n}.{mn}", m


@pytest.mark.parametrize("modname", MODULES)
def test_public_api_has_numpydoc_parameters_and_returns(modname):
    found = list(public_api(modname))
    assert found, f"{modname}: no public function or class found"
    bad = [p for name, obj in found for p in problems(obj, name)]
    assert not bad, "\n".join(bad)


def test_the_checker_finds_what_is_missing():
    def good(x, y=1.0, *rest, **kw):
        """One line.

        Parameters
        ----------
        x, y : float
            Distances [m].
        *rest : float
            More.
        **kw
            Options.

        Returns
        -------
        float
            Sum [m].
        """
        return x + y

    def no_returns(x):
        """Doc.

        Parameters
        ----------
        x : float
            Thing.
        """
        return x

    def bare_and_missing(x, y):
        """Doc.

        Parameters
        ----------
        x : float
        z : float
            Not in the signature.
        """

    def nested_return_only(x):
        """Doc.

        Parameters
        ----------
        x : int
            Thing.
        """
        def inner():
            return 1
        inner()

    assert problems(good, "good") == []
    assert problems(no_returns, "f") == ["f: returns a value but has no Returns section"]
    assert problems(bare_and_missing, "g") == ["g: Parameters lacks ['y']",
                                               "g: Parameters entries without a description ['x']",
                                               "g: Parameters names what the signature does not have ['z']"]
    assert problems(nested_return_only, "h") == []
    assert problems(lambda: None, "k") == ["k: no docstring"]
