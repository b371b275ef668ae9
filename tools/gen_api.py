"""Write docs/api.md, the Python API reference, from the docstrings and signatures of the public API.

    python tools/gen_api.py           # rewrite docs/api.md
    python tools/gen_api.py --check   # exit 1 if docs/api.md is out of date (the test suite runs this)
"""

from __future__ import annotations

import argparse
import enum
import importlib
import inspect
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "api.md"

# (module, names): what a script imports; the order of the reference
SECTIONS = [
    ("ubswarm_mesh.client", ["Swarm", "MissionHandle", "Robot", "MissionInfo", "SubtaskInfo", "Events", "Message", "Undecodable"]),
    ("ubswarm_mesh.mesh.connect", ["resolve_connection", "swarm_name"]),
    ("ubswarm_mesh.errors", None),  # every name of __all__
]

HEADER = """# Python API reference

Generated from the docstrings by `python tools/gen_api.py`; do not edit by hand
(`tests/test_api_docs.py` fails when this file is out of date). [Script the swarm](scripting.md)
shows the API in use; `examples/` has whole scripts.
"""


def _doc(obj: object) -> str:
    return inspect.cleandoc(obj.__doc__) if obj.__doc__ else ""


def _signature(fn: object) -> str:
    try:
        sig = inspect.signature(fn)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return "(...)"
    parts: list[str] = []
    star = False
    for p in sig.parameters.values():
        if p.name == "self":
            continue
        if p.kind is p.KEYWORD_ONLY and not star:
            parts.append("*")
            star = True
        text = p.name
        if p.kind is p.VAR_POSITIONAL:
            text, star = "*" + text, True
        elif p.kind is p.VAR_KEYWORD:
            text = "**" + text
        if p.annotation is not p.empty:
            text += f": {p.annotation if isinstance(p.annotation, str) else inspect.formatannotation(p.annotation)}"
        if p.default is not p.empty:
            d = p.default
            text += f" = {type(d).__name__}.{d.name}" if isinstance(d, enum.Enum) else f" = {d!r}"
        parts.append(text)
    ret = sig.return_annotation
    arrow = "" if ret is sig.empty else f" -> {ret if isinstance(ret, str) else inspect.formatannotation(ret)}"
    return f"({', '.join(parts)}){arrow}"


def _item(head: str, doc: str) -> str:
    return f"- **`{head}`**" + (f"\n\n  {doc.replace(chr(10), chr(10) + '  ')}" if doc else "")


def _members(cls: type) -> list[str]:
    out = []
    for name, member in cls.__dict__.items():
        if name.startswith("_"):
            continue
        if isinstance(member, property):
            out.append(_item(name, _doc(member)).replace("`**", "`** (property)", 1))
        elif isinstance(member, staticmethod | classmethod):
            continue
        elif inspect.isfunction(member):
            out.append(_item(f"{name}{_signature(member)}", _doc(member)))
    return out


def _fields(cls: type) -> list[str]:
    import dataclasses

    if not dataclasses.is_dataclass(cls):
        return []
    return [f"`{f.name}: {f.type}`" for f in dataclasses.fields(cls) if not f.name.startswith("_")]


def render() -> str:
    lines = [HEADER]
    for modname, names in SECTIONS:
        mod = importlib.import_module(modname)
        lines.append(f"## `{modname}`\n")
        if _doc(mod):
            lines.append(_doc(mod) + "\n")
        for name in names or list(mod.__all__):
            obj = getattr(mod, name)
            if inspect.isclass(obj):
                bases = [b.__name__ for b in obj.__bases__ if b is not object]
                lines.append(f"### class `{name}`" + (f"({', '.join(bases)})" if bases else "") + "\n")
                if _doc(obj):
                    lines.append(_doc(obj) + "\n")
                fields = _fields(obj)
                if fields:
                    lines.append("Fields: " + ", ".join(fields) + ".\n")
                elif "__init__" in obj.__dict__ and not issubclass(obj, BaseException):
                    lines.append(f"`{name}{_signature(obj.__init__)}`\n")
                members = _members(obj)
                if members:
                    lines.append("\n".join(members) + "\n")
            else:
                lines.append(f"### `{name}{_signature(obj)}`\n")
                if _doc(obj):
                    lines.append(_doc(obj) + "\n")
    return "\n".join(lines).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="only check that docs/api.md is up to date")
    args = p.parse_args(argv)
    text = render()
    if args.check:
        if not OUT.is_file() or OUT.read_text() != text:
            print(f"{OUT.relative_to(ROOT)} is out of date: run python tools/gen_api.py", file=sys.stderr)
            return 1
        return 0
    OUT.write_text(text)
    print(f"wrote {OUT.relative_to(ROOT)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
