"""Every public function, class, method and property of aosim/ and services/ has a numpydoc docstring.

"Public" is what a user or a stage author can reach: a name without a leading underscore, defined in
(not imported into) a module whose own dotted path has no private part. A method that overrides a
documented method of a base class without a docstring of its own inherits the base's (the stage hooks:
``setup``/``step`` are documented once on ``aosim.Stage``), so it is not checked again.

The checks are numpydoc's own validator (``numpydoc.validate``), restricted to the codes that make
the style: a one-line summary, every parameter documented with a type and a description (units and
array shapes go in the description), a Returns (or Yields) section where something is returned. The
codes that are a matter of taste (extended summary, See Also, Examples, capitalisation, the position
of the opening line) are left to the writer.
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import warnings
from collections import defaultdict

import pytest

validate = pytest.importorskip("numpydoc.validate").validate

CHECKED = {
    "GL08": "no docstring",
    "SS01": "no summary",
    "SS06": "summary longer than one line",
    "PR01": "a parameter is not documented",
    "PR02": "a documented parameter does not exist",
    "PR03": "parameters documented out of order",
    "PR04": "a parameter has no type",
    "PR07": "a parameter has no description",
    "PR10": "no space before the colon",
    "RT01": "no Returns section",
    "RT03": "a returned value has no description",
    "YD01": "no Yields section",
}


def _module_names() -> list[str]:
    names = []
    for top in ("aosim", "aosim.services"):
        package = importlib.import_module(top)
        names.append(top)
        for info in pkgutil.walk_packages(package.__path__, top + "."):
            parts = info.name.split(".")
            if any(p.startswith("_") for p in parts):
                continue
            names.append(info.name)
    return sorted(set(names))


def _area(module: str) -> str:
    parts = module.split(".")
    if parts[:2] == ["aosim", "services"]:
        return ".".join(parts[1:3]) if len(parts) > 2 else "services"
    return ".".join(parts[:2])


def _inherits_doc(cls: type, name: str) -> bool:
    for base in cls.__mro__[1:]:
        member = base.__dict__.get(name)
        if member is not None and getattr(member, "__doc__", None):
            return True
    return False


def _public_objects(module_name: str) -> list[str]:
    module = importlib.import_module(module_name)
    found = []
    for name, obj in vars(module).items():
        if name.startswith("_") or getattr(obj, "__module__", None) != module_name:
            continue
        if not (inspect.isfunction(obj) or inspect.isclass(obj)):
            continue
        found.append(f"{module_name}.{name}")
        if inspect.isclass(obj):
            for member_name, member in vars(obj).items():
                if member_name.startswith("_"):
                    continue
                if isinstance(member, (staticmethod, classmethod)):
                    member = member.__func__
                if not (inspect.isfunction(member) or isinstance(member, property)):
                    continue
                if not getattr(member, "__doc__", None) and _inherits_doc(obj, member_name):
                    continue
                found.append(f"{module_name}.{name}.{member_name}")
    return found


def _by_area() -> dict[str, list[str]]:
    areas: dict[str, list[str]] = defaultdict(list)
    for module in _module_names():
        if module.endswith("__main__"):
            continue
        areas[_area(module)].extend(_public_objects(module))
    return {area: names for area, names in areas.items() if names}


AREAS = _by_area()


def violations(qualified_names: list[str]) -> list[str]:
    """Return one line per numpydoc violation among `qualified_names` (only the CHECKED codes)."""
    lines = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for qualified in qualified_names:
            for code, message in validate(qualified)["errors"]:
                if code in CHECKED:
                    lines.append(f"{qualified}: {code} {message}")
    return lines


@pytest.mark.parametrize("area", sorted(AREAS))
def test_public_docstrings_are_numpydoc(area: str) -> None:
    found = violations(AREAS[area])
    assert not found, f"{len(found)} numpydoc violations in {area}:\n" + "\n".join(found)


if __name__ == "__main__":  # `python tests/test_docstrings.py [AREA ...]`: the violations, one per line
    import sys

    wanted = sys.argv[1:] or sorted(AREAS)
    total = 0
    for area in wanted:
        found = violations(AREAS.get(area, []))
        total += len(found)
        print(f"## {area}: {len(AREAS.get(area, []))} objects, {len(found)} violations")
        print("\n".join(found))
    sys.exit(1 if total else 0)
