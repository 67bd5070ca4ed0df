"""Issue 12's "done when", held to the tree: short functions, one command-line parser, the
FMU files named in one place, a layout section that names every module."""
import ast
import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MAX_LINES = 80


def sources():
    """Every tracked Python file outside tests/, with its syntax tree."""
    names = subprocess.run(["git", "ls-files", "*.py"], capture_output=True, text=True,
                           cwd=ROOT, check=True).stdout.split()
    for name in names:
        if not name.startswith("tests/") and (ROOT / name).is_file():
            yield name, ast.parse((ROOT / name).read_text(), name)


def docstrings(tree) -> set:
    """The ids of the docstring nodes of a module, its classes and its functions."""
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if (body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
                    and isinstance(body[0].value.value, str)):
                found.add(id(body[0].value))
    return found


def test_no_function_outside_tests_is_over_80_lines():
    long = [f"{name}::{node.name} ({node.end_lineno - node.lineno + 1} lines)"
            for name, tree in sources() for node in ast.walk(tree)
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
            and node.end_lineno - node.lineno + 1 > MAX_LINES]
    assert not long, "\n".join(long)


def test_only_the_cli_and_the_build_script_parse_arguments():
    parsers = [f"{name}:{node.lineno}" for name, tree in sources()
               if not name.startswith("cartpole/cli/") and name != "build.py"
               for node in ast.walk(tree)
               if (isinstance(node, ast.Attribute) and node.attr == "ArgumentParser")
               or (isinstance(node, ast.Name) and node.id == "ArgumentParser")]
    assert not parsers, ("an argument parser beside the `cartpole` command: "
                         + ", ".join(parsers))


def test_the_fmu_files_are_named_only_in_cosim_paths():
    """Code names the FMU and SSP files through :mod:`cartpole.cosim.paths` (docstrings may
    mention them)."""
    pattern = re.compile(r"CartPole\w*\.(fmu|ssp)\b")
    found = []
    for name, tree in sources():
        if not name.startswith("cartpole/") or name == "cartpole/cosim/paths.py":
            continue
        docs = docstrings(tree)
        found += [f"{name}:{node.lineno}: {node.value!r}" for node in ast.walk(tree)
                  if isinstance(node, ast.Constant) and isinstance(node.value, str)
                  and id(node) not in docs and pattern.search(node.value)]
    assert not found, "\n".join(found)


def test_the_layout_section_names_every_module():
    """Every module of cartpole/ but the subcommands' (cli/: one module per subcommand) is
    named in the layout block of docs/reference/layout.md."""
    block = (ROOT / "docs" / "reference" / "layout.md").read_text().split("```", 2)[1]
    words = set(re.findall(r"[A-Za-z_]\w*", block))
    missing = sorted(str(p.relative_to(ROOT)) for p in (ROOT / "cartpole").rglob("*.py")
                     if p.stem not in ("__init__", "__main__") and "cli" not in p.parts
                     and p.stem not in words)
    assert not missing, "docs/reference/layout.md does not name " + ", ".join(missing)


def modules() -> dict:
    """``{dotted module name: tracked file}`` of every project module outside tests/."""
    names = subprocess.run(["git", "ls-files", "*.py"], capture_output=True, text=True,
                           cwd=ROOT, check=True).stdout.split()
    return {n[:-3].replace("/", ".").removesuffix(".__init__"): n for n in names
            if not n.startswith("tests/")}


def imports(name: str, tree) -> set:
    """The project's modules that ``name`` (a tracked file) imports anywhere in it: every
    ``import`` and ``from ... import`` node of its tree, those inside functions (imported
    when called) and under ``try`` included, relative imports resolved, and ``from PACKAGE
    import MODULE`` counted as that module."""
    package = name[:-3].replace("/", ".").removesuffix(".__init__").split(".")
    if not name.endswith("__init__.py"):
        package = package[:-1]
    known = modules()
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = package[:len(package) - node.level + 1] if node.level else []
            module = ".".join(base + ([node.module] if node.module else []))
            for alias in node.names:
                sub = f"{module}.{alias.name}"
                found.add(sub if sub in known else module)
    return {m for m in found if m.split(".")[0] in ("plant", "controller", "fmu_src",
                                                     "cartpole", "build")}


# What each layer may import of the project (the README's "What depends on what"): a layer
# never imports one above it, not even inside a function.
MAY_IMPORT = {
    "plant": ("plant",),
    "controller": ("controller", "plant"),
    "fmu_src": ("fmu_src",),                        # and, bundled beside it, the two above
    "cartpole.cosim": ("plant", "controller", "cartpole.errors", "cartpole.signals",
                       "cartpole.results", "cartpole.cosim"),
    "cartpole.results": ("plant", "controller", "cartpole.errors", "cartpole.results"),
    "cartpole.hil": ("plant", "controller", "cartpole.errors", "cartpole.signals",
                     "cartpole.cosim", "cartpole.results", "cartpole.hil"),
    "cartpole.studies": ("plant", "controller", "cartpole.errors", "cartpole.signals",
                         "cartpole.cosim", "cartpole.results", "cartpole.hil",
                         "cartpole.studies"),
}


def test_imports_flow_one_way_down_the_layers():
    wrong = []
    for name, tree in sources():
        module = name[:-3].replace("/", ".")
        layer = next((k for k in MAY_IMPORT if module == k or module.startswith(k + ".")
                      or module.startswith(k.replace(".", "/"))), None)
        if layer is None:
            continue
        for imported in imports(name, tree):
            if not any(imported == ok or imported.startswith(ok + ".")
                       for ok in MAY_IMPORT[layer]):
                wrong.append(f"{name} imports {imported}")
    assert not wrong, "\n".join(wrong)


def test_no_module_imports_itself_through_others():
    """No import circle, function-local imports included: a module that needs another's
    helper while that one needs it back means the helper belongs below both."""
    graph = {m: imports(n, ast.parse((ROOT / n).read_text(), n)) & set(modules())
             for m, n in modules().items() if (ROOT / n).is_file()}
    circles = []

    def visit(module, path, seen):
        for nxt in sorted(graph.get(module, ())):
            if nxt == path[0]:
                circles.append(" -> ".join(path + [nxt]))
            elif nxt not in seen and nxt > path[0]:     # each circle once, from its least module
                seen.add(nxt)
                visit(nxt, path + [nxt], seen)

    for start in sorted(graph):
        visit(start, [start], {start})
    assert not circles, "import circles:\n" + "\n".join(sorted(set(circles))[:20])
