"""The floating-point build of the kernels: float32 (default) or float64.

The choice is made once per process, before ``warpdem`` is imported, by the environment variable
``WARPDEM_PRECISION`` (``float32`` or ``float64``; the command line's ``--precision`` sets it).

The kernels in ``warpdem.kernels`` are written once, in float32 spelling (``float``, ``wp.vec3``,
plain float literals), the way Warp's own examples are.  For the float64 build the import of each
kernel module goes through :class:`_Float64Finder`, which rewrites the module's syntax tree before it
is compiled -- a build-time type, like a C++ template instantiated for ``double``:

* the type name ``float`` becomes ``wp.float64`` (annotations, ``dtype=float``, casts ``float(x)``
  inside Warp functions, kernels and structs; a host-side ``float(x)`` stays Python's);
* the float32 vector and matrix types ``wp.vec2/3/4``, ``wp.mat22/33/44`` and ``wp.quat`` become
  their ``d`` forms;
* inside Warp functions, kernels and structs every float literal ``c`` and Warp constant (``wp.pi``)
  becomes ``wp.float64(c)`` (Warp types a bare literal as float32, and refuses float64-float32
  arithmetic), and so does the value of a module-level ``wp.constant(c)``.

What is spelled explicitly stays as written: ``wp.float64`` sums, ``wp.float32`` (the bit-pattern
maxima of the Courant check and of the HSMAC residual), integer types.  The rewritten source is written to
``<cache>/float64/<module>.py`` (``WARPDEM_CACHE``, else ``~/.cache/warpdem``), so tracebacks and
Warp's kernel cache see real source; Warp compiles it as its own module (a different source hash).

Host code allocates through :data:`real`, :data:`vec3`, :data:`vec4` and :data:`np_real`, so both
builds share one code path.  A mismatch cannot pass silently: Warp refuses a float32 array for a
float64 parameter.
"""

from __future__ import annotations

import ast
import importlib.abc
import importlib.machinery
import importlib.util
import os
import sys
import tempfile
from pathlib import Path

import numpy as np
import warp as wp

from .errors import ConfigError

CHOICES = ("float32", "float64")
_name = os.environ.get("WARPDEM_PRECISION", "float32").strip().lower() or "float32"
if _name not in CHOICES:  # the environment is wrong before any command runs: say so and stop (status 2)
    sys.stderr.write(
        f"error: WARPDEM_PRECISION = {_name!r} must be one of {CHOICES} (the floating-point build of kernels)\n"
    )
    raise SystemExit(2)

#: "float32" or "float64": the build of this process
PRECISION: str = _name
FLOAT64: bool = PRECISION == "float64"
#: the kernels' real scalar, vector and matrix types, and the NumPy scalar type of host copies
real = wp.float64 if FLOAT64 else wp.float32
vec3 = wp.vec3d if FLOAT64 else wp.vec3f
vec4 = wp.vec4d if FLOAT64 else wp.vec4f
mat33 = wp.mat33d if FLOAT64 else wp.mat33f
np_real = np.float64 if FLOAT64 else np.float32

#: the package whose modules are rewritten for the float64 build
KERNEL_PACKAGE = "warpdem.kernels"
_DOUBLE = {
    "vec2": "vec2d",
    "vec3": "vec3d",
    "vec4": "vec4d",
    "mat22": "mat22d",
    "mat33": "mat33d",
    "mat44": "mat44d",
    "quat": "quatd",
}

#: Warp's float32 constants (wp.pi, ...), wrapped like literals
_CONSTANTS = {"pi", "tau", "e", "inf", "nan", "half_pi", "phi", "ln2", "ln10", "log2e", "log10e"}


def _is_wp(node: ast.AST, names: set[str]) -> bool:
    """``node`` is ``wp.<one of names>`` (or ``warp.<name>``)."""
    return (
        isinstance(node, ast.Attribute)
        and node.attr in names
        and isinstance(node.value, ast.Name)
        and node.value.id in ("wp", "warp")
    )


def _warp_decorated(node: ast.AST) -> bool:
    """A function or class under ``@wp.func``, ``@wp.kernel(...)``, ``@wp.struct`` and the like, or
    ``@stage`` (a kernel and its function, :mod:`warpdem.kernels.stage`)."""
    for d in getattr(node, "decorator_list", []):
        target = d.func if isinstance(d, ast.Call) else d
        if _is_wp(target, {"func", "kernel", "struct", "func_native", "func_grad", "func_replay"}):
            return True
        if isinstance(target, ast.Name) and target.id == "stage":
            return True
    return False


def _f64(node: ast.AST) -> ast.Call:
    return ast.Call(
        func=ast.Attribute(value=ast.Name(id="wp", ctx=ast.Load()), attr="float64", ctx=ast.Load()),
        args=[node],
        keywords=[],
    )


class _Float64Rewrite(ast.NodeTransformer):
    """The float32 -> float64 rewrite of one kernel module (see the module docstring)."""

    def __init__(self) -> None:
        self.depth = 0  # > 0 inside a Warp function, kernel or struct

    def _scoped(self, node):
        inside = _warp_decorated(node)
        self.depth += inside
        node.decorator_list = [self.visit(d) for d in node.decorator_list]
        for field in ("args", "returns", "body"):
            value = getattr(node, field, None)
            if isinstance(value, list):
                setattr(node, field, [self.visit(v) for v in value])
            elif value is not None:
                setattr(node, field, self.visit(value))
        self.depth -= inside
        return node

    visit_FunctionDef = _scoped
    visit_ClassDef = _scoped

    def visit_arguments(self, node):
        self.generic_visit(node)  # annotations; the defaults of a Warp function are literals too
        return node

    def visit_Name(self, node):
        if node.id == "float" and isinstance(node.ctx, ast.Load):
            return ast.copy_location(
                ast.Attribute(value=ast.Name(id="wp", ctx=ast.Load()), attr="float64", ctx=ast.Load()), node
            )
        return node

    def visit_Attribute(self, node):
        if self.depth > 0 and _is_wp(node, _CONSTANTS):
            return ast.copy_location(_f64(node), node)
        if _is_wp(node, set(_DOUBLE)):
            return ast.copy_location(ast.Attribute(value=node.value, attr=_DOUBLE[node.attr], ctx=node.ctx), node)
        self.generic_visit(node)
        return node

    def visit_Call(self, node):
        if self.depth == 0 and isinstance(node.func, ast.Name) and node.func.id == "float":
            node.args = [self.visit(a) for a in node.args]  # Python's float() on the host
            return node
        if (
            self.depth == 0
            and _is_wp(node.func, {"constant"})
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and type(node.args[0].value) is float
        ):
            node.args[0] = ast.copy_location(_f64(node.args[0]), node.args[0])
            return node
        if self.depth > 0 and _is_wp(node.func, {"float64"}) and len(node.args) == 1:
            if isinstance(node.args[0], ast.Constant):
                return node  # already wp.float64(c)
        self.generic_visit(node)
        return node

    def visit_Constant(self, node):
        if self.depth > 0 and type(node.value) is float:
            return ast.copy_location(_f64(node), node)
        return node

    def visit_Expr(self, node):
        if isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
            return node  # docstrings
        self.generic_visit(node)
        return node


def rewrite_float64(source: str, filename: str = "<kernels>") -> str:
    """The float64 build of one kernel module's source (see the module docstring)."""
    tree = _Float64Rewrite().visit(ast.parse(source, filename))
    ast.fix_missing_locations(tree)
    header = (
        f"# Generated by warpdem.precision from {filename}: the float64 build of that module.\n"
        "# Do not edit; edit the original, which is written in float32 spelling.\n"
    )
    return header + ast.unparse(tree) + "\n"


def cache_root() -> Path:
    """warpdem's cache: ``WARPDEM_CACHE``, else ``$XDG_CACHE_HOME/warpdem`` (``~/.cache/warpdem``)."""
    root = os.environ.get("WARPDEM_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "warpdem"
    )
    return Path(root)


def generated_dir() -> Path:
    return cache_root() / "float64"


def write_generated(out: Path, text: str) -> Path:
    """Write generated source to ``out`` unless it already holds ``text`` (atomic: parallel runs)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    if not out.exists() or out.read_text(encoding="utf-8") != text:
        fd, tmp = tempfile.mkstemp(dir=out.parent, suffix=".tmp")
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, out)
    return out


class _Float64Loader(importlib.abc.SourceLoader):
    def __init__(self, fullname: str, origin: str) -> None:
        self.fullname, self.origin = fullname, origin
        self.generated: Path | None = None

    def get_filename(self, fullname: str) -> str:
        if self.generated is None:
            text = rewrite_float64(Path(self.origin).read_text(encoding="utf-8"), self.origin)
            self.generated = write_generated(generated_dir() / f"{fullname}.py", text)
        return str(self.generated)

    def get_data(self, path: str) -> bytes:
        return Path(path).read_bytes()

    def path_stats(self, path):  # no bytecode cache for generated modules
        raise OSError


class _Float64Finder(importlib.abc.MetaPathFinder):
    """Serves the modules of ``warpdem.kernels`` rewritten to float64."""

    def find_spec(self, fullname, path, target=None):
        if not fullname.startswith(KERNEL_PACKAGE + ".") or fullname.count(".") != 2:
            return None
        spec = importlib.machinery.PathFinder.find_spec(fullname, path)
        if spec is None or spec.origin is None or not spec.origin.endswith(".py"):
            return None
        loader = _Float64Loader(fullname, spec.origin)
        return importlib.util.spec_from_file_location(fullname, loader.get_filename(fullname), loader=loader)


def install() -> None:
    """Route the kernel modules through the float64 rewrite (a no-op for the float32 build)."""
    if not FLOAT64:
        return
    loaded = [m for m in sys.modules if m.startswith(KERNEL_PACKAGE + ".")]
    if loaded:
        raise ConfigError(f"WARPDEM_PRECISION=float64 was set after the kernels were imported ({loaded[0]})")
    if not any(isinstance(f, _Float64Finder) for f in sys.meta_path):
        sys.meta_path.insert(0, _Float64Finder())
