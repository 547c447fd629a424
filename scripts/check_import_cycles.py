#!/usr/bin/env python3
"""Import circles between the files of a crate: a CI gate (`.ci/run`).

Each `.rs` file of a crate's `src/` is one module. File A uses file B when
its code (comments stripped) names a path into B: `crate::b::..`,
`super::b::..`, or an item of a `use super::{b, ..}` group. A module using
its own parent or child is allowed (a child sees its parent's items; a
parent declares its children); any other strongly connected set of modules
is a circle, which means that what the files share belongs in a module of
its own that both use (ARCHITECTURE.md, "Tests and layout rules").

Usage: scripts/check_import_cycles.py [SRC_DIR ...]  (default: every crate's
src/, the root's src/ and python/src). Exits 1 and names each circle.
"""

import glob
import os
import re
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def module_path(src, path):
    parts = os.path.relpath(path, src)[:-3].split(os.sep)
    if parts[-1] in ("mod", "lib", "main"):
        parts = parts[:-1]
    return tuple(parts)


def resolve(base, path):
    """`base` + `path` with each `super` popping one level."""
    out = list(base)
    for p in path:
        if p == "super":
            if out:
                out.pop()
        elif p == "crate":
            out = []
        else:
            out.append(p)
    return out


def uses(src, modules, module, path):
    text = re.sub(r"//[^\n]*", "", open(path, encoding="utf-8").read())
    # A file's parent module is where `super` starts (for `a/b.rs` and
    # `a/b/mod.rs` alike: `module[:-1]`).
    parent = list(module[:-1])
    found = set()

    def add(full):
        for k in range(len(full), 0, -1):
            t = tuple(full[:k])
            if t in modules:
                if t != module:
                    found.add(t)
                return

    for m in re.finditer(r"\b(crate|super)((?:::\w+)+)", text):
        base = [] if m.group(1) == "crate" else parent
        add(resolve(base, m.group(2).split("::")[1:]))
    for m in re.finditer(r"\b(crate|super)((?:::\w+)*)::\{([^}]*)\}", text):
        base = [] if m.group(1) == "crate" else parent
        prefix = m.group(2).split("::")[1:]
        for item in m.group(3).split(","):
            name = item.strip().split("::")[0].split(" ")[0]
            if name:
                add(resolve(base, prefix + [name]))
    return found


def circles(src):
    files = glob.glob(os.path.join(src, "**", "*.rs"), recursive=True)
    modules = {module_path(src, f): f for f in files}
    related = lambda a, b: a[: len(b)] == b or b[: len(a)] == a
    edges = {
        m: {t for t in uses(src, modules, m, f) if not related(m, t)}
        for m, f in modules.items()
    }
    # Tarjan's strongly connected components.
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted("::".join(c) or "(root)" for c in comp))

    sys.setrecursionlimit(10000)
    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def main():
    dirs = sys.argv[1:] or (
        sorted(glob.glob(os.path.join(ROOT, "crates", "*", "src")))
        + [os.path.join(ROOT, "src"), os.path.join(ROOT, "python", "src")]
    )
    bad = 0
    for src in dirs:
        for comp in circles(src):
            bad += 1
            print(f"{os.path.relpath(src, ROOT)}: import circle between {', '.join(comp)}")
    if bad:
        print(f"{bad} import circle(s): move what the files share into a module both use")
        return 1
    print(f"no import circles in {len(dirs)} source trees")
    return 0


if __name__ == "__main__":
    sys.exit(main())
