#!/usr/bin/env python3
"""Patch an installed lerobot 0.6.1 so that it imports on CPython 3.11.

lerobot 0.6.1 declares Requires-Python >=3.12, but only five of its modules use
3.12-only syntax (PEP 695 type parameters / `type` aliases). This script rewrites
exactly those constructs into 3.11-compatible equivalents:

  processor/pipeline.py          class DataProcessorPipeline[TInput, TOutput](HubMixin):
                                 -> class DataProcessorPipeline(HubMixin, Generic[TInput, TOutput]):
                                    (TInput/TOutput are already module-level TypeVars)
  motors/motors_bus.py           type NameOrID = ... / type Value = ...   -> plain assignments
  datasets/streaming_dataset.py  class Backtrackable[T]:
                                 -> T = TypeVar("T"); class Backtrackable(Generic[T]):
  datasets/aggregate.py          type FeatureDict / ChunkFile / VideoIndexState = ... -> plain assignments
  utils/io_utils.py              def deserialize_json_into_object[T: JsonLike](...)
                                 -> T = TypeVar("T", bound=JsonLike); def deserialize_json_into_object(...)

Usage:
    python patch_lerobot_py311.py /path/to/site-packages   # the dir that contains lerobot/
    python patch_lerobot_py311.py --check /path/to/site-packages  # report only, write nothing

Idempotent: a second run finds nothing to change. Prints every change it makes,
then byte-compiles each of the five files with the running interpreter.
Exit code 0 on success, 1 if an expected construct was neither found nor already
patched (i.e. a different lerobot version), 2 on a compile error.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

MARK = "# py311-patch"
IMPORT_LINE = f"from typing import Generic, TypeVar  {MARK}\n"


def _sub_type_alias(text: str, name: str) -> tuple[str, list[str]]:
    """`type NAME = RHS` at column 0 -> `NAME = RHS`."""
    pat = re.compile(rf"^type {re.escape(name)} = (.*)$", re.M)
    changes: list[str] = []

    def repl(m: re.Match[str]) -> str:
        new = f"{name} = {m.group(1)}  {MARK}: was PEP 695 'type' alias"
        changes.append(f"{m.group(0)!r} -> {new!r}")
        return new

    return pat.sub(repl, text), changes


def _already(text: str, needle: str) -> bool:
    return needle in text


def patch_pipeline(text: str) -> tuple[str, list[str], bool]:
    old = "class DataProcessorPipeline[TInput, TOutput](HubMixin):"
    new = f"class DataProcessorPipeline(HubMixin, Generic[TInput, TOutput]):  {MARK}: was PEP 695 [TInput, TOutput]"
    if old in text:
        text = text.replace(old, new, 1)
        changes = [f"{old!r} -> {new!r}"]
        if IMPORT_LINE not in text:
            # insert the typing import right before the TypeVar definitions block
            anchor = 'TInput = TypeVar("TInput")'
            if anchor not in text:
                raise RuntimeError("pipeline.py: TInput TypeVar definition not found")
            text = text.replace(anchor, IMPORT_LINE + anchor, 1)
            changes.append(f"inserted {IMPORT_LINE.strip()!r} before {anchor!r}")
        return text, changes, True
    return text, [], _already(text, "class DataProcessorPipeline(HubMixin, Generic[TInput, TOutput]):")


def _type_aliases(*names: str):
    """The patch of a module whose PEP 695 `type` aliases `names` become plain assignments."""

    def patch(text: str) -> tuple[str, list[str], bool]:
        changes: list[str] = []
        ok = True
        for name in names:
            text, ch = _sub_type_alias(text, name)
            changes += ch
            ok = ok and (bool(ch) or re.search(rf"^{name} = .*{MARK}", text, re.M) is not None)
        return text, changes, ok

    return patch


def _generic_class_or_def(
    text: str, old: str, typevar: str, new: str, done: str
) -> tuple[str, list[str], bool]:
    """Replaces one PEP 695 generic header `old` by the `typevar` definition and `new`."""
    if old in text:
        new = f"{IMPORT_LINE}{typevar}  {MARK}\n\n\n{new}"
        text = text.replace(old, new, 1)
        return text, [f"{old!r} -> {new!r}"], True
    return text, [], _already(text, done)


def _generic(old: str, typevar: str, done: str, params: str):
    """The patch of a module whose PEP 695 generic header `old` (type parameters `params`)
    becomes the `typevar` definition and the 3.11 header `done`."""
    new = f"{done}  {MARK}: was PEP 695 {params}"
    return lambda text: _generic_class_or_def(text, old, typevar, new, done)


PATCHES = {
    "processor/pipeline.py": patch_pipeline,
    "motors/motors_bus.py": _type_aliases("NameOrID", "Value"),
    "datasets/streaming_dataset.py": _generic(
        "class Backtrackable[T]:",
        'T = TypeVar("T")',
        "class Backtrackable(Generic[T]):",
        "[T]",
    ),
    "datasets/aggregate.py": _type_aliases("FeatureDict", "ChunkFile", "VideoIndexState"),
    "utils/io_utils.py": _generic(
        "def deserialize_json_into_object[T: JsonLike](fpath: Path, obj: T) -> T:",
        'T = TypeVar("T", bound=JsonLike)',
        "def deserialize_json_into_object(fpath: Path, obj: T) -> T:",
        "[T: JsonLike]",
    ),
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("site_packages", type=Path, help="site-packages directory containing lerobot/")
    ap.add_argument("--check", action="store_true", help="report what would change; write nothing")
    args = ap.parse_args()

    pkg = args.site_packages / "lerobot"
    if not (pkg / "__init__.py").is_file():
        print(f"error: {pkg} is not a lerobot package directory", file=sys.stderr)
        return 1

    status = 0
    for rel, fn in PATCHES.items():
        path = pkg / rel
        if not path.is_file():
            print(f"[MISSING] {rel}")
            status = 1
            continue
        src = path.read_text(encoding="utf-8")
        new, changes, ok = fn(src)
        if changes:
            verb = "would patch" if args.check else "patched"
            print(f"[{verb}] {rel}")
            for c in changes:
                print(f"    {c}")
            if not args.check:
                path.write_text(new, encoding="utf-8")
                # drop a stale cached bytecode compiled from the old source (harmless if absent)
                for pyc in (path.parent / "__pycache__").glob(path.stem + ".*.pyc"):
                    pyc.unlink()
        elif ok:
            print(f"[already patched] {rel}")
        else:
            print(f"[NOT FOUND] {rel}: expected construct neither present nor already patched")
            status = 1

    if not args.check:
        for rel in PATCHES:
            path = pkg / rel
            if path.is_file():
                try:
                    compile(path.read_text(encoding="utf-8"), str(path), "exec")
                except SyntaxError as e:
                    print(f"[SYNTAX ERROR] {rel}: {e}")
                    status = 2
        if status == 0:
            print(f"all {len(PATCHES)} files compile under Python {sys.version.split()[0]}")
    return status


if __name__ == "__main__":
    sys.exit(main())
