"""The code's shape: no module reaches into another object's private members; no import cycle among
warpdem's modules; every kernel parameter's name says whether the kernel stores into it; the step's
operations go through warpdem.ops; kernels/ holds device code only.  Reference: the source itself (read with ast)."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: the project's code (the tests may look inside what they test)
SOURCES = sorted(p for d in ("warpdem", "kernels", "scenes", "benchmarks") for p in ROOT.glob(f"{d}/*.py"))

#: the accesses of a private name through something other than ``self``/``cls`` that are not another
#: object's (a class's own static helper reached through the class): none today
OWN: set = set()


def _private(name) -> bool:
    return isinstance(name, str) and name.startswith("_") and not name.startswith("__")


def _private_accesses(path: Path) -> set[tuple[str, str]]:
    """``owner._name``, ``getattr(owner, "_name", ...)`` where owner is not self or cls, and ``from module
    import _name`` (Warp's private members included: the code uses Warp's public API only)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Attribute) and _private(node.attr):
            owner, attr = node.value, node.attr
        elif (
            isinstance(node, ast.Call)
            and getattr(node.func, "id", None) in ("getattr", "hasattr", "setattr")
            and len(node.args) >= 2
            and isinstance(node.args[1], ast.Constant)
            and _private(node.args[1].value)
        ):
            owner, attr = node.args[0], node.args[1].value
        elif isinstance(node, ast.ImportFrom) and node.module and any(_private(a.name) for a in node.names):
            out |= {(path.name, f"{node.module}.{a.name}") for a in node.names if _private(a.name)}
            continue
        else:
            continue
        if isinstance(owner, ast.Name) and owner.id in ("self", "cls"):
            continue
        out.add((path.name, f"{ast.unparse(owner)}.{attr}"))
    return out


def test_no_module_touches_another_objects_private_members():
    found = set().union(*(_private_accesses(p) for p in SOURCES))
    assert found - OWN == set(), sorted(found - OWN)
    assert OWN - found == set(), f"no longer there, drop from the list: {sorted(OWN - found)}"


def test_the_check_sees_private_imports_and_attributes(tmp_path):
    made_up = tmp_path / "made_up.py"
    made_up.write_text("from warpdem.persistent import PersistentSteps, _If\nx = obj._hidden\ny = self._own\n")
    assert _private_accesses(made_up) == {("made_up.py", "warpdem.persistent._If"), ("made_up.py", "obj._hidden")}


def test_benchmarks_import_what_exists():
    """Every name a benchmark script imports from warpdem (or from a sibling script) exists: a script
    left behind by a change of the code fails here, not on the day it is run."""
    import importlib.util

    scripts = {p.stem: p for p in ROOT.glob("benchmarks/*.py")}
    missing = []
    for path in scripts.values():
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.ImportFrom) or node.level or not node.module:
                continue
            if node.module.split(".")[0] == "warpdem":
                module = importlib.import_module(node.module)
                names = set(dir(module))
                for a in node.names:  # a submodule imported by name counts too
                    if a.name not in names and importlib.util.find_spec(f"{node.module}.{a.name}") is None:
                        missing.append(f"{path.name}: {node.module}.{a.name}")
            elif node.module in scripts:
                tree = ast.parse(scripts[node.module].read_text())
                defined = {n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
                defined |= {
                    t.id for n in tree.body if isinstance(n, ast.Assign) for t in n.targets if isinstance(t, ast.Name)
                }
                missing += [f"{path.name}: {node.module}.{a.name}" for a in node.names if a.name not in defined]
    assert missing == []


def test_no_import_cycle_among_warpdem_modules():
    """Module-level and function-level imports of warpdem's own modules, as a graph: no cycle."""
    names = {p.stem: p for p in ROOT.glob("warpdem/*.py")}
    graph: dict[str, set[str]] = {n: set() for n in names}
    for name, path in names.items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module:
                target = node.module.split(".")[0]
                if target in names and target != name:
                    graph[name].add(target)
            elif isinstance(node, ast.ImportFrom) and node.level == 1 and node.module is None:
                graph[name] |= {a.name for a in node.names if a.name in names}
    graph.pop("__init__", None)
    for deps in graph.values():
        deps.discard("__init__")
    state: dict[str, int] = {}

    def visit(n: str, path: list[str]) -> None:
        state[n] = 1
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                raise AssertionError(f"import cycle: {' -> '.join([*path, n, m])}")
            if m not in state:
                visit(m, [*path, n])
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n, [])


# ------------------------------------------------------------------ kernel parameters: _in / _out / _inout
#: Warp's atomics store into their first argument (their returned old value is a slot, not a read of
#: the data: an atomic counter or sum is an output)
ATOMICS = {f"atomic_{op}" for op in ("add", "sub", "max", "min", "cas", "exch", "and", "or", "xor")}


def _decorated(fn: ast.FunctionDef) -> bool:
    for d in fn.decorator_list:
        t = d.func if isinstance(d, ast.Call) else d
        if (t.attr if isinstance(t, ast.Attribute) else getattr(t, "id", "")) in ("kernel", "func", "stage"):
            return True
    return False


def _root_node(node):
    """The name ``a`` of ``a[...]``, ``a.u[...]``, ``a.u`` (the node itself for a name)."""
    while isinstance(node, (ast.Subscript, ast.Attribute)):
        node = node.value
    return node


def _root(node) -> str | None:
    node = _root_node(node)
    return node.id if isinstance(node, ast.Name) else None


#: structs that hold evolving arrays (checked as an array is; other structs' arrays are tables built
#: once at set-up and are not checked)
STATE_STRUCTS = {
    "FaceField",
    "ParticleMotion",
    "NeighborSlots",
    "HistorySlots",
    "CellSlots",
    "FluidAtParticles",
    "StepClock",
}


def _is_array(arg: ast.arg) -> bool:
    """An array parameter, or a struct of evolving arrays (:data:`STATE_STRUCTS`)."""
    if arg.annotation is None:
        return False
    text = ast.unparse(arg.annotation)
    return "array" in text or text in STATE_STRUCTS


def _statement_chains(fn: ast.FunctionDef) -> dict[int, tuple]:
    """Each expression node's place: the chain of (statement list, index) from the body down to the
    statement that holds it."""
    owner = {}

    def visit(stmts, chain):
        for i, st in enumerate(stmts):
            here = (*chain, (id(stmts), i))
            for value in (v for _, v in ast.iter_fields(st)):
                if isinstance(value, list) and value and isinstance(value[0], ast.stmt):
                    visit(value, here)
                else:
                    for sub in value if isinstance(value, list) else [value]:
                        if isinstance(sub, ast.AST):
                            owner.update((id(n), here) for n in ast.walk(sub))

    visit(fn.body, ())
    return owner


def _dominates(store: tuple, read: tuple) -> bool:
    """Whether a store (chain, 1) surely runs before a read (chain, 0): its statement comes earlier in a
    statement list that holds the read (not inside an ``if`` or a loop the read is outside of)."""
    s, r = store[0], read[0]
    k = len(s) - 1
    if len(r) <= k or r[:k] != s[:k] or r[k][0] != s[k][0]:
        return False
    return r[k][1] > s[k][1] or (r[k][1] == s[k][1] and len(r) == len(s) and store[1] < read[1])


def parameter_use(sources: list[str]) -> dict[str, dict[str, tuple[bool, bool]]]:
    """For every ``wp.kernel``/``wp.func`` of the sources and each of its array parameters: (whether it
    stores into it, whether some read of its data can come before any store), through the ``wp.func``s
    it calls (to a fixed point).  A store is an assignment to ``a[...]`` (an augmented one reads first)
    or an atomic on ``a``; a read is any other use of ``a`` but its ``shape``; passing ``a`` to a
    function stores and reads it where that function's parameter does.  A store covers the reads of
    later statements of its own statement list (and of the lists inside them)."""
    fns = {}
    for src in sources:
        for node in ast.parse(src).body:
            if isinstance(node, ast.FunctionDef) and _decorated(node):
                fns[node.name] = node
    found = {}  # name -> (params, stores, reads, calls)
    for name, fn in fns.items():
        params = [a.arg for a in fn.args.args if _is_array(a)]
        chain = _statement_chains(fn)
        stores, reads, calls, skip = [], [], [], set()
        for node in ast.walk(fn):
            if isinstance(node, (ast.Assign, ast.AugAssign)):
                for t in node.targets if isinstance(node, ast.Assign) else [node.target]:
                    if isinstance(t, ast.Subscript) and _root(t) in params:
                        stores.append((_root(t), (chain[id(t)], 1)))
                        skip.add(id(_root_node(t)))
                        if isinstance(node, ast.AugAssign):
                            reads.append((_root(t), (chain[id(t)], 0)))
            elif isinstance(node, ast.Attribute) and node.attr == "shape":
                skip.add(id(node.value))
            elif isinstance(node, ast.Call):
                callee = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
                args = [(i, a) for i, a in enumerate(node.args)] + [(k.arg, k.value) for k in node.keywords]
                for key, a in args:
                    if callee in ATOMICS and key == 0 and _root(a) in params:  # (a field of a struct too)
                        stores.append((_root(a), (chain[id(node)], 1)))
                        skip.add(id(_root_node(a)))
                    elif callee in fns and _root(a) in params and isinstance(a, (ast.Name, ast.Attribute)):
                        cparams = [c.arg for c in fns[callee].args.args]
                        target = cparams[key] if isinstance(key, int) else key
                        calls.append((_root(a), callee, target, chain[id(node)]))
                        skip.add(id(_root_node(a)))
        for node in ast.walk(fn):
            if isinstance(node, ast.Name) and node.id in params and id(node) not in skip:
                reads.append((node.id, (chain[id(node)], 0)))
        found[name] = (params, stores, reads, calls)

    def use(name):
        params, stores, reads, calls = found[name]
        out = {}
        for p in params:
            mine = [s for q, s in stores if q == p]
            early = any(not any(_dominates(s, r) for s in mine) for q, r in reads if q == p)
            out[p] = (bool(mine), early)
        return out

    summary = {name: use(name) for name in fns}
    changed = True
    while changed:
        changed = False
        for name, (_, stores, reads, calls) in found.items():
            for arg, callee, target, where in calls:
                stored, early = summary[callee].get(target, (False, False))
                for flag, events, event in ((stored, stores, (arg, (where, 1))), (early, reads, (arg, (where, 0)))):
                    if flag and event not in events:
                        events.append(event)
            new = use(name)
            changed |= new != summary[name]
            summary[name] = new
    return summary


def misnamed_parameters(sources: list[str]) -> list[str]:
    """Array parameters whose name does not say what the function does with them: ``_out`` stored into
    (and read, if at all, after that), ``_inout`` read before it is stored into (the result depends on
    what it held), any other name never stored into."""
    bad = []
    for name, params in parameter_use(sources).items():
        for p, (stored, reads_first) in params.items():
            want = ("_inout" if reads_first else "_out") if stored else ""
            have = "_inout" if p.endswith("_inout") else "_out" if p.endswith("_out") else ""
            if want != have:
                role = {"_inout": "read before stored", "_out": "stored before any read", "": "only read"}[want]
                bad.append(f"{name}({p}): {role}, so its name should end in {want or 'neither _out nor _inout'}")
    return bad


def misordered_parameters(sources: list[str]) -> list[str]:
    """Kernels with a parameter that is only read after one they store into (``_out``/``_inout``): a
    kernel's parameters come as the model and the state it reads, then what it writes (MuJoCo Warp's
    groups).  The ``wp.func``s are helpers with their own argument order and are not held to it."""
    bad = []
    for src in sources:
        for node in ast.parse(src).body:
            if not (isinstance(node, ast.FunctionDef) and _decorated(node)):
                continue
            if not any(ast.unparse(d).split("(")[0].endswith(("kernel", "stage")) for d in node.decorator_list):
                continue
            names = [a.arg for a in node.args.args]
            written = [i for i, n in enumerate(names) if n.endswith(("_out", "_inout"))]
            late = [n for i, n in enumerate(names) if written and i > written[0] and i not in written]
            if late:
                bad.append(f"{node.name}: {', '.join(late)} only read, after {names[written[0]]}")
    return bad


def test_kernel_parameter_names_say_what_the_kernel_does():
    sources = [p.read_text() for p in sorted(ROOT.glob("kernels/*.py"))]
    bad = misnamed_parameters(sources)
    assert bad == [], "\n".join(bad)


def test_kernel_parameters_come_read_then_written():
    sources = [p.read_text() for p in sorted(ROOT.glob("kernels/*.py"))]
    bad = misordered_parameters(sources)
    assert bad == [], "\n".join(bad)


PUT = """
@wp.func
def put(a_out: wp.array(dtype=float), i: int, x: float):
    a_out[i] = x
"""


def test_parameter_check_sees_stores_and_reads_through_functions():
    """The checker itself, on a made-up module: each misnaming it must report, and none else."""
    src = (
        PUT
        + """
@wp.func
def bump(a: wp.array(dtype=float), i: int):
    a[i] += 1.0

@stage
def k(i: int, x: wp.array(dtype=float), y_out: wp.array(dtype=float), z_out: wp.array(dtype=float),
      w: wp.array(dtype=float), n_out: wp.array(dtype=int), s_inout: wp.array(dtype=float),
      q_out: wp.array(dtype=float)):
    put(y_out, i, x[i])
    z_out[i] = z_out[i] + 1.0
    put(w, i, 0.0)
    wp.atomic_add(n_out, 0, 1)
    s_inout[i] = float(s_inout.shape[0])
    bump(q_out, i)
"""
    )
    assert sorted(misnamed_parameters([src])) == [
        "bump(a): read before stored, so its name should end in _inout",
        "k(q_out): read before stored, so its name should end in _inout",
        "k(s_inout): stored before any read, so its name should end in _out",
        "k(w): stored before any read, so its name should end in _out",
        "k(z_out): read before stored, so its name should end in _inout",
    ]
    assert misordered_parameters([src]) == ["k: w only read, after y_out"]  # (the funcs are not held to it)


def test_parameter_check_sees_the_arrays_of_a_face_field():
    """A FaceField parameter is checked as an array: stores into its fields, atomics on them and their
    passing to a function that stores count; a struct of set-up tables (MacGrid) is not checked."""
    src = (
        """
@wp.kernel
def k(a: FaceField, b_out: FaceField, c: FaceField, d_out: FaceField, e_inout: FaceField, h: FaceField,
      g: MacGrid):
    i = wp.tid()
    b_out.u[i] = a.v[i]
    wp.atomic_add(c.w, i, 1.0)
    d_out.u[i] = d_out.u[i] + 1.0
    e_inout.v[i] = 0.0
    put(h.u, i, a.w[i])
    g.table[i] = 1.0
"""
        + PUT
    )
    assert sorted(misnamed_parameters([src])) == [
        "k(c): stored before any read, so its name should end in _out",
        "k(d_out): read before stored, so its name should end in _inout",
        "k(e_inout): stored before any read, so its name should end in _out",
        "k(h): stored before any read, so its name should end in _out",
    ]


# ------------------------------------------------------------------ the step's operations go through warpdem.ops
#: the modules a step runs through: what the persistent kernel records (warpdem/ops.py)
STEP_MODULES = [
    *sorted(ROOT.glob("kernels/*.py")),
    *(ROOT / "warpdem" / f"{n}.py" for n in ("simulation", "dem", "fluid", "fluid_step", "coupling", "pore_pressure")),
]
WARP_OPERATIONS = {"launch", "launch_tiled", "copy", "capture_if", "capture_while"}


def direct_warp_operations(source: str) -> list[str]:
    """Calls of Warp's launch-like functions (``wp.launch(...)`` ...) and of ``.zero_()``/``.fill_()``."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            f = node.func
            if isinstance(f.value, ast.Name) and f.value.id == "wp" and f.attr in WARP_OPERATIONS:
                found.append(f"line {node.lineno}: wp.{f.attr}")
            elif f.attr in ("zero_", "fill_"):
                found.append(f"line {node.lineno}: .{f.attr}")
    return found


def test_the_step_launches_through_warpdem_ops():
    """A step's launches, copies, fills and device-side branches go through warpdem.ops (what the persistent
    kernel records); one made directly through Warp would run during the recording instead."""
    found = {p.name: direct_warp_operations(p.read_text()) for p in STEP_MODULES}
    assert {k: v for k, v in found.items() if v} == {}
    assert direct_warp_operations("wp.launch(k, dim=1)\na.zero_()\nb.fill_(1)\nops.launch(k, 1)") == [
        "line 1: wp.launch",
        "line 2: .zero_",
        "line 3: .fill_",
    ]


# ------------------------------------------------------------------ kernels/ holds device code only
#: what a module of kernels/ may define at its top level, besides constants: Warp's device code
DEVICE_DECORATORS = {"stage", "wp.func", "wp.func_native", "wp.struct"}
#: the module of kernels/ that defines how a kernel is declared (``@stage``), itself no device code
STAGE_MODULE = "stage.py"


def host_code(source: str) -> list[str]:
    """The top-level functions and classes that are not Warp kernels, functions or structs, and the
    imports of anything but Warp and kernels/' own modules."""
    found = []
    for node in ast.parse(source).body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            names = {ast.unparse(d.func if isinstance(d, ast.Call) else d) for d in node.decorator_list}
            if not names & DEVICE_DECORATORS:
                found.append(f"line {node.lineno}: {node.name}")
        elif isinstance(node, ast.Import):
            found += [f"line {node.lineno}: import {a.name}" for a in node.names if a.name != "warp"]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module.split(".")[0] != "warp":
            found.append(f"line {node.lineno}: from {node.module}")
    return found


def test_kernels_hold_device_code_only():
    """The launchers (the host side of each stage) live in warpdem/ (dem.py, fluid_step.py, coupling.py,
    pore_pressure.py); kernels/ holds the kernels, their functions and structs, and constants.  Every
    kernel is a ``@stage`` (kernels/stage.py), whose function the persistent step kernel calls: a plain
    ``@wp.kernel`` is reported as well."""
    found = {p.name: host_code(p.read_text()) for p in sorted(ROOT.glob("kernels/*.py")) if p.name != STAGE_MODULE}
    assert {k: v for k, v in found.items() if v} == {}
    declaring = [f.split(": ", 1)[1] for f in host_code((ROOT / "kernels" / STAGE_MODULE).read_text())]
    assert declaring == ["import inspect", "stage"]  # the decorator alone
    made_up = (
        "import warp as wp\nimport numpy as np\nfrom warpdem import ops\nfrom .fluid_bc import MacGrid\n"
        "@stage(indices=2)\ndef k(i: int, j: int):\n    pass\n@wp.func(inline=True)\ndef f(a: int):\n    return a\n"
        "def launch(m):\n    pass\nclass Holder:\n    pass\n@wp.kernel\ndef plain(a: int):\n    pass\n"
    )
    assert host_code(made_up) == [
        "line 2: import numpy",
        "line 3: from warpdem",
        "line 11: launch",
        "line 13: Holder",
        "line 16: plain",
    ]


# ------------------------------------------------------------------ a State array keeps its name into the kernels
#: a kernel parameter that receives State arrays of more than one field, by design: the solids the table
#: carried (cell_solid while no table moves the fixed particles, else the Work's cell_carried), and the
#: porosities at the start of a fluid substep (face_porosity_prev at the first, face_porosity after it)
SHARED_PARAMETERS = {
    ("porosity_from_solid", "cell_carried"),
    ("predict_listed", "eps_old"),
    ("predict_interior", "eps_old"),
}


def _field_names(state) -> dict[int, set[str]]:
    """id(array) -> the names a kernel parameter of it may carry: its field's and its checkpoint name."""
    from warpdem.model import declarations

    names: dict[int, set[str]] = {}
    for prefix, record in state.records():
        for field in declarations(record):
            arrays = getattr(record, field)
            for a in arrays if isinstance(arrays, list) else [arrays]:
                names.setdefault(id(a), set()).update({field, f"{prefix}{field}"})
    names.setdefault(id(state.cell_p_ex), set()).add("cell_p_ex")
    return names


def misnamed_state_parameters(sim, steps: int = 2, program=None) -> list[str]:
    """The kernel parameters of ``sim``'s program (or of ``program(first, count)``) that receive a
    State array (directly, or as a face field of three) under a name other than its field's (``<field>``,
    ``<field>_in``, ``_out``, ``_inout``; MuJoCo Warp's provenance rule)."""
    import inspect

    from warpdem.ops import If, Launch, While, record

    names = _field_names(sim.state_data)
    views = sim.work.fluid.views if sim.work.fluid is not None else {}
    for key, entry in list(views.items()):  # a kernel takes a field's flat view: it names the same array
        if isinstance(key, int) and key in names and isinstance(entry, tuple):
            names[id(entry[1])] = names[key]

    def launches(ops):
        for op in ops:
            if isinstance(op, Launch):
                yield op
            elif isinstance(op, If):
                yield from launches(op.on_true)
            elif isinstance(op, While):
                yield from launches(op.body)

    found = set()
    for op in (op for step in record(program or sim.program, steps) for op in launches(step)):
        kernel = op.kernel.func.__name__
        for param, arg in zip(inspect.signature(op.kernel.func).parameters, op.args, strict=False):
            target = getattr(arg, "u", arg)  # a FaceField: its u-faces' array
            fields = names.get(id(target))
            if fields is None or (kernel, param) in SHARED_PARAMETERS:
                continue
            base = param.removesuffix("_inout").removesuffix("_out").removesuffix("_in")
            if base not in fields:
                found.add(f"{kernel}({param}) <- {sorted(fields)[0]}")
    return sorted(found)


def test_state_arrays_keep_their_names_into_the_kernels():
    """Every State array a step passes to a kernel arrives under its field's name: a coupled scene with the
    paper's pore pressure and the implicit drag exchange (every stage of the step), and a made-up misnaming
    is reported."""
    import numpy as np

    import warpdem as wd
    from warpdem.coupling import CouplingConfig
    from warpdem.fluid import FluidConfig, FluidGrid
    from warpdem.pore_pressure import PorePressureConfig

    b = wd.SceneBuilder()
    mat = wd.Material(1e7, 0.3, 2500.0)
    x = np.stack(np.meshgrid(*[np.arange(2) * 2.2e-3 + 1.5e-3] * 3, indexing="ij"), -1).reshape(-1, 3)
    b.add_particles(x, 1e-3, mat)
    b.add_plane((0, 0, 0), (0, 0, 1), mat)
    grid = FluidGrid((3, 3, 3), (2e-3,) * 3)
    coupling = CouplingConfig(drag_exchange="implicit")  # (its drag-rate sampling too)
    b.set_fluid(grid, FluidConfig(velocity_scale=0.05), coupling, PorePressureConfig("paper"))
    sim = wd.Simulation(b.finalize("cpu"), dt=1e-5)
    assert misnamed_state_parameters(sim) == []
    names = _field_names(sim.state_data)
    assert {"particle_x", "face_velocity", "cell_p_ex", "solver_stats", "neighbor_x_ref"} <= set().union(
        *names.values()
    )


def test_the_step_is_data_in_the_order_of_its_stages():
    """``step.program`` is one step as data (the operations the stages launch): for a coupled step at the end
    of a fluid interval its launches come in the order of docs/architecture.md, and the persistent kernel,
    the captured graph and the wide launches are made from the same list (``Simulation.program``)."""
    import numpy as np

    import warpdem as wd
    from warpdem import ops
    from warpdem.coupling import CouplingConfig
    from warpdem.fluid import FluidConfig, FluidGrid
    from warpdem.pore_pressure import PorePressureConfig
    from warpdem.step import program

    b = wd.SceneBuilder()
    mat = wd.Material(1e7, 0.3, 2500.0)
    x = np.stack(np.meshgrid(*[np.arange(2) * 2.2e-3 + 1.5e-3] * 3, indexing="ij"), -1).reshape(-1, 3)
    b.add_particles(x, 1e-3, mat)
    b.add_plane((0, 0, 0), (0, 0, 1), mat)
    b.set_fluid(
        FluidGrid((3, 3, 3), (2e-3,) * 3),
        FluidConfig(velocity_scale=0.05),
        CouplingConfig(),
        PorePressureConfig("paper"),
    )
    sim = wd.Simulation(b.finalize("cpu"), dt=1e-5, fluid_substeps=2)
    m, s, w = sim.model, sim.state_data, sim.work

    def names(ops_list):
        return [op.kernel.func.__name__ if isinstance(op, ops.Launch) else type(op).__name__ for op in ops_list]

    first, second = program(m, s, w, 0, 1), program(m, s, w, 1, 1)  # inside a fluid interval, and at its end
    assert names(first) == ["If", "eval_contacts", "integrate_particles", "advance_clock"]
    stages = names(second)
    order = ["eval_contacts", "integrate_particles", "porosity_from_solid", "generate_excess_pressure",
             "predict_listed", "hsmac_begin", "While", "hsmac_finish", "sample_fluid", "advance_clock"]  # fmt: skip
    assert [n for n in stages if n in order] == order, stages
    assert stages[0] == "If" and stages[1] == "Zero"  # neighbours when the skin demands; the gate's sums cleared
    assert names(sim.program(0, 2)) == names(first) + stages
