"""How much machine code one step of the persistent kernel runs through, per operation (no GPU needed).

The step's kernel calls every recorded launch's stage function (``warpdem.persistent``), so one step walks
through a few hundred kB of sm_90 code once.  ``benchmarks/persistent_icache.py`` measured on the
H200 what cold code costs inside such a kernel (~190 ns per 3 kB, ~62 ns per kB), so this static
count bounds the step's instruction-fetch share without a GPU:

* the generated kernel of the seed slab (or the 3-D case) for sm_<arch>: its size (.text of the
  cubin), registers, stack frame and spills (``ptxas -v``), for each ``--contact-lanes`` value;
* each recorded operation of one step (in order, a device-side loop's body once) with the size of
  its kernel compiled alone for the same arch (the graph path's kernel: the stage it calls is the
  one the persistent kernel calls, so about the same size).

Warp's NVRTC writes PTX (no GPU needed) and the CUDA toolkit's ``ptxas`` assembles it, as in
``fluid_throughput.py --ptxas``.

    python benchmarks/persistent_code_size.py
    python benchmarks/persistent_code_size.py --contact-lanes 1 3
"""

from __future__ import annotations

import argparse
import json
import shutil
import struct
import tempfile
from pathlib import Path

from fluid_throughput import resources, run_ptxas
from seed_common import add_case_arguments, running_case, start

from warpdem import precision
from warpdem.ops import If, Launch, While, record
from warpdem.persistent import PersistentSteps


def text_sections(cubin: Path) -> dict[str, int]:
    """{kernel name: bytes of its .text section} of a 64-bit ELF cubin."""
    b = cubin.read_bytes()
    if b[:4] != b"\x7fELF" or b[4] != 2:
        raise ValueError(f"{cubin}: not a 64-bit ELF file")
    (shoff,) = struct.unpack_from("<Q", b, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", b, 0x3A)
    headers = [struct.unpack_from("<IIQQQQIIQQ", b, shoff + k * shentsize) for k in range(shnum)]
    names_at = headers[shstrndx][4]
    out = {}
    for h in headers:
        name = b[names_at + h[0] : b.index(b"\0", names_at + h[0])].decode()
        if name.startswith(".text."):
            out[name[len(".text.") :]] = h[5]
    return out


def step_ops(ops: list, path: str = "") -> list[tuple[str, object]]:
    """(where, kernel) of each launch of one step, in order; both branches, a loop's body once."""
    out = []
    for op in ops:
        if isinstance(op, Launch):
            out.append((path, op.kernel))
        elif isinstance(op, If):
            out += step_ops(op.on_true, path + "if ")
            out += step_ops(op.on_false, path + "else ")
        elif isinstance(op, While):
            out += step_ops(op.body, path + "loop ")
    return out


def kernel_size(kernel, arch: int, ptxas: str, folder: Path, cache: dict) -> tuple[int, dict]:
    """Bytes of sm_<arch> code and the resources of ``kernel`` compiled alone (its module's cubin)."""
    module = kernel.module
    if module.name not in cache:
        sub = folder / f"m{len(cache)}"
        sub.mkdir()
        cubin = sub / "module.cubin"
        report = run_ptxas(ptxas, module, arch, sub, cubin)
        cache[module.name] = (text_sections(cubin), resources(report))
    sizes, res = cache[module.name]
    prefix = f"{kernel.key.rsplit('.', 1)[-1]}_"
    hits = [k for k in sizes if k.startswith(prefix) and k.endswith("_cuda_kernel_forward")]
    if len(hits) != 1:
        raise RuntimeError(f"{kernel.key}: {len(hits)} matching sections in the cubin of {module.name}")
    return sizes[hits[0]], res.get(hits[0], {})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_case_arguments(ap, device=False)
    ap.add_argument("--substeps", type=int, default=1, help="fluid sub-cycling N")
    ap.add_argument("--arch", type=int, default=90, help="sm_ARCH (90: H100 and H200)")
    ap.add_argument("--block-dim", type=int, default=256)
    ap.add_argument("--contact-lanes", type=int, nargs="+", default=[1])
    ap.add_argument("--ns-per-kb", type=float, default=62.0, help="cold-code cost inside the kernel [ns/kB]")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    module = start(args)
    ptxas = shutil.which("ptxas") or next(
        (str(p) for p in sorted(Path("/usr/local").glob("cuda*/bin/ptxas")) if p.exists()), None
    )
    if ptxas is None:
        raise SystemExit("ptxas not found (the CUDA toolkit): no sm_ARCH sizes")
    result = {"case": args.case, "precision": precision.PRECISION, "arch": args.arch, "N": args.substeps}
    print(f"case {args.case}, {precision.PRECISION}, N = {args.substeps}, sm_{args.arch}, block {args.block_dim}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        kernels = []
        for lanes in args.contact_lanes:
            p = module.Params(
                fluid_substeps=args.substeps, step_kernel="graph", block_dim=args.block_dim, contact_lanes=lanes
            )
            sim = running_case(p, "cpu")
            plan = PersistentSteps(  # built on the CPU, written for CUDA
                sim.program, sim.step_period, "cpu", args.block_dim, written_for="cuda"
            )
            folder = tmp / f"k{len(kernels)}"
            folder.mkdir()
            cubin = folder / "kernel.cubin"
            report = resources(run_ptxas(ptxas, plan.module, args.arch, folder, cubin))
            size = next(v for k, v in text_sections(cubin).items() if k.startswith("persistent_steps_"))
            res = next(v for k, v in report.items() if k.startswith("persistent_steps_"))
            row = {"contact_lanes": lanes, "bytes": size, **res}
            kernels.append(row)
            if lanes == args.contact_lanes[0]:
                steps = record(sim.program, sim.step_period)
        print(f"\n{'lanes':>5} {'kB':>7} {'regs':>5} {'stack B':>8} {'spill st':>8} {'spill ld':>8}")
        for r in kernels:
            print(
                f"{r['contact_lanes']:>5} {r['bytes'] / 1024:>7.1f}"
                f" {r.get('registers', 0):>5} "
                f"{r.get('stack', 0):>8} {r.get('spill_st', 0):>8} {r.get('spill_ld', 0):>8}"
            )
        result["kernels"] = kernels

        cache: dict = {}
        result["steps"] = []
        shapes = {}  # the period's distinct step structures (sequence of operations), first step of each
        for k, ops in enumerate(steps):
            shapes.setdefault(tuple((w, kern.key) for w, kern in step_ops(ops)), k)
        for k in shapes.values():
            rows = []
            lanes = args.contact_lanes[0]
            print(f"\nstep {k} of a period of {len(steps)} ({len(shapes)} structure(s)), contact lanes {lanes}:")
            print(f"{'where':>10} {'operation':32s} {'kB':>6} {'regs':>5}")
            for where, kernel in step_ops(steps[k]):
                size, res = kernel_size(kernel, args.arch, ptxas, tmp, cache)
                rows.append({"where": where.strip(), "kernel": kernel.key, "bytes": size, **res})
                name = kernel.key.rsplit(".", 1)[-1]
                print(f"{where:>10} {name:32s} {size / 1024:>6.1f} {res.get('registers', 0):>5}")
            total = sum(r["bytes"] for r in rows)
            usual = sum(r["bytes"] for r in rows if not r["where"].startswith(("if", "else")))
            cold = args.ns_per_kb * usual / 1024 / 1000
            print(f"{'':>10} {'sum (each operation once)':32s} {total / 1024:>6.1f}")
            print(
                f"{'':>10} {'sum without the conditionals':32s} {usual / 1024:>6.1f}   (no neighbour rebuild) "
                f"-> cold code ~{cold:.1f} us per step at {args.ns_per_kb:.0f} ns/kB"
            )
            result["steps"].append({"step": k, "ops": rows, "bytes": total, "bytes_without_conditionals": usual})
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
