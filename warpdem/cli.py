"""The ``warpdem`` command: run, list and inspect scenes.

warpdem run SCENE [--device D] [--precision float32|float64] [--out DIR] [--set k=v ...] [--config F.toml]
            [--force] [--quiet] [--duration T] [--resume CHECKPOINT]
            [--replicas M] [--sweep key=v1,v2,...]... [--keep i,j,...]   (an ensemble: warpdem/replicas.py)
            [--cluster tcp://HOST:PORT|local:N|slurm:FILE.toml|pbs:FILE.toml]  (on Dask: warpdem/cluster.py)
warpdem list
warpdem info DIR
"""

from __future__ import annotations

import argparse
import dataclasses
import errno
import importlib
import importlib.util
import inspect
import json
import logging
import math
import pkgutil
import sys
from pathlib import Path

from . import precision
from .errors import ConfigError, SimulationError
from .runner import Interrupted
from .scene import (
    add_common_arguments,
    apply_overrides,
    check_memory,
    config_data,
    device_bytes,
    load_toml,
    read_toml,
    run_scene,
    scene_precision,
    select_precision,
    world_footprint,
)

log = logging.getLogger("warpdem")
#: OSError numbers that mean "cannot write there" (reported in one line, status 2)
WRITE_ERRORS = (errno.ENOSPC, errno.EDQUOT, errno.EACCES, errno.EROFS, errno.EPERM)
#: exit status when a simulation failed: a run's SimulationError, or an ensemble that ran to its end
#: with some worlds failed (their rows in replicas.csv say why; the other worlds' results are complete)
EXIT_FAILED = 3


def scene_names() -> list[str]:
    import warpdem.scenes as pkg

    return sorted(m.name for m in pkgutil.iter_modules(pkg.__path__) if not m.name.startswith("_"))


def load_scene(name: str):
    """A scene module by name (from warpdem.scenes) or by path to a scene script."""
    path = Path(name)
    if path.suffix == ".py" and path.exists():
        spec = importlib.util.spec_from_file_location(path.stem, path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module, path.stem
    if name not in scene_names():
        import difflib

        close = difflib.get_close_matches(name, scene_names(), n=1)
        hint = f"; did you mean '{close[0]}'?" if close else ""
        raise ConfigError(f"unknown scene '{name}'{hint} (see `warpdem list`)")
    return importlib.import_module(f"warpdem.scenes.{name}"), name


def _cmd_list(_args) -> int:
    for name in scene_names():
        try:
            desc = importlib.import_module(f"warpdem.scenes.{name}").DESCRIPTION
        except Exception as exc:  # a broken scene should not hide the others
            desc = f"(cannot import: {exc})"
        print(f"{name:24s} {desc}")
    return 0


def _cmd_run(args) -> int:
    name = args.scene
    resume = None
    ensemble = _ensemble_file(args.resume) if args.resume else None
    refuse_idle_flags(args, ensemble)
    if ensemble is not None:
        return _cmd_run_ensemble(args, ensemble)
    if args.replicas is not None or args.sweep or args.keep is not None:
        return _cmd_run_ensemble(args, None)
    if args.cluster is not None:
        raise ConfigError("--cluster runs an ensemble: give --replicas M (or --sweep, or --resume OUT/ensemble.toml)")
    if args.resume:
        resume = Path(args.resume)
        cfg = resume.parent / "config.toml"
        if not resume.exists() or not cfg.exists():
            raise ConfigError(f"--resume {resume}: needs the checkpoint and the config.toml of its run folder")
        args.config = str(cfg)
    if args.config:
        name = name or config_data(args).get("scene")
        args.device = args.device or config_data(args).get("device")
    if name is None:
        raise ConfigError("warpdem run needs a SCENE (or --config of a previous run)")
    module, name = load_scene(name)
    check_config_keys(args, name)
    _select_precision(args, module, args.device)
    overrides = {}
    if args.duration is not None:
        overrides[_duration_key(module, name)] = args.duration
    summary = run_scene(module, name, args, overrides, resume=resume)
    print(json.dumps(summary, indent=2, default=str))
    _animate_after(args, Path(summary["out"]))
    return 0


def refuse_idle_flags(args, ensemble: Path | None) -> None:
    """No flag is ignored: a flag that the command's form never uses is refused by name (status 2) before
    anything is read or written.  With --resume the run continues in the checkpoint's folder with the
    parameters of its config.toml (or ensemble.toml), so --config, --force and another --out have no
    effect; a single run's checkpoint takes no ensemble flags, and an ensemble's resume takes neither
    those (its ensemble.toml holds them) nor --set or --duration (its finished worlds keep the parameters
    they ran with); --keep chooses among an
    ensemble's worlds and has no effect without --replicas or --sweep."""
    given = {"--replicas": args.replicas is not None, "--sweep": bool(args.sweep), "--keep": args.keep is not None}
    ensemble_flags = [flag for flag, on in given.items() if on]
    if args.resume:
        folder = ensemble.parent if ensemble is not None else Path(args.resume).parent
        kept = f"a resumed run continues in its own folder {folder} with the parameters recorded there"
        if args.config is not None:
            raise ConfigError(f"--config {args.config} with --resume: {kept}; drop --config")
        if args.force:
            raise ConfigError(f"--force with --resume: {kept}, and --force has no effect")
        if args.out is not None and Path(args.out).resolve() != folder.resolve():
            raise ConfigError(f"--out {args.out} with --resume: {kept}")
        if ensemble is None and ensemble_flags:
            raise ConfigError(
                f"{' '.join(ensemble_flags)} with --resume {args.resume}: a single run's checkpoint; an ensemble "
                "resumes from its ensemble.toml (warpdem run --resume OUT/ensemble.toml)"
            )
        if ensemble is not None and ensemble_flags:
            raise ConfigError("--resume of an ensemble takes its replicas, sweeps and --keep from its ensemble.toml")
        if ensemble is not None and (args.set or args.duration is not None):
            flag = "--set" if args.set else "--duration"
            raise ConfigError(
                f"{flag} with --resume of an ensemble: its worlds resume with the parameters of {ensemble}"
            )
    elif ensemble_flags == ["--keep"]:
        raise ConfigError(
            f"--keep {args.keep}: it chooses the worlds of an ensemble that write USD and figures, and has no "
            "effect without --replicas or --sweep"
        )


#: what a --config (a run's config.toml) holds beside its parameters; an ensemble's also ENSEMBLE_KEYS
CONFIG_KEYS = ("scene", "device", "precision", "params")
ENSEMBLE_KEYS = ("replicas", "sweep", "keep", "cluster")


def check_config_keys(args, name: str, ensemble: bool = False) -> None:
    """Everything a --config (with a ``[params]`` table) holds is used or refused: its scene must be the
    run's, and keys that this run does not read (an ensemble's replicas, sweeps and --keep, unless it is
    the ensemble.toml being resumed) are refused by name.  Its device is used unless --device is given,
    its build unless --precision is (:func:`run_precision`)."""
    data = config_data(args)
    recorded = data.get("scene")
    if recorded is not None and recorded != name:
        raise ConfigError(f"--config {args.config} is of scene {recorded!r}, not {name!r}: name that scene or none")
    if "params" in data:
        unused = sorted(set(data) - set(CONFIG_KEYS) - (set(ENSEMBLE_KEYS) if ensemble else set()))
        if unused:
            kind = (
                "an ensemble's file: resume it with --resume; a new ensemble takes --replicas and --sweep"
                if set(unused) <= set(ENSEMBLE_KEYS)
                else f"a run reads {', '.join(CONFIG_KEYS)}"
            )
            raise ConfigError(f"--config {args.config}: {', '.join(unused)} would be ignored ({kind})")


def _ensemble_file(path: str) -> Path | None:
    """``--resume`` of an ensemble: its ensemble.toml, or the folder holding one (else None)."""
    from .replicas import ENSEMBLE_FILE

    p = Path(path)
    if p.is_dir() and (p / ENSEMBLE_FILE).exists():
        return p / ENSEMBLE_FILE
    return p if p.name == ENSEMBLE_FILE else None


def _cmd_run_ensemble(args, resume: Path | None) -> int:
    """``--replicas M --sweep key=v1,v2 --keep i,j`` (warpdem/replicas.py); ``--resume OUT/ensemble.toml``."""
    from .cluster import cluster_engine
    from .replicas import run_ensemble
    from .scene import prepare_out, resolve_device, scene_params

    name = args.scene
    engine = cluster_engine(args.cluster, args.device, resume)  # --cluster, or the resumed one's (cluster.py)
    if resume is not None:
        if not resume.exists():
            raise ConfigError(f"--resume {resume}: no such file")
        args.config = str(resume)
        recorded = config_data(args)
        name = name or recorded.get("scene")
        args.device = args.device or recorded.get("device")
        replicas = int(recorded.get("replicas", 1))
        sweeps = list(recorded.get("sweep") or [])
        keep = recorded.get("keep")
    else:
        replicas, sweeps, keep = (1 if args.replicas is None else args.replicas), list(args.sweep), args.keep
        if args.config:
            name = name or config_data(args).get("scene")
            args.device = args.device or config_data(args).get("device")
    if name is None:
        raise ConfigError("warpdem run --replicas needs a SCENE")
    module, name = load_scene(name)
    check_config_keys(args, name, ensemble=resume is not None)
    devices = [d.strip() for d in (args.device or "").split(",") if d.strip()] or [None]
    _select_precision(args, module, devices[0])
    overrides = {}
    if args.duration is not None:
        overrides[_duration_key(module, name)] = args.duration
    params = scene_params(module, args, overrides)
    devices = [resolve_device(d) for d in devices]
    if resume is None:  # the memory check counts this host's devices: with a cluster, the workers' are elsewhere
        check_ensemble(module, name, params, replicas, sweeps, keep, devices if args.cluster is None else None)
    out = resume.parent if resume is not None else prepare_out(args.out or Path("runs") / name, args.force)
    with engine as cluster:  # None: in this process
        summary = run_ensemble(
            module, name, params, out, devices, replicas, sweeps, keep, args.quiet, resume is not None, cluster
        )
    print(json.dumps({k: v for k, v in summary.items() if k != "combinations"}, indent=2, default=str))
    _animate_after(args, out)
    return EXIT_FAILED if summary["failed"] else 0


def check_ensemble(
    module, name: str, params, replicas: int, sweeps: list[str], keep: str | None, devices: list[str] | None
) -> None:
    """What refuses an ensemble from its flags alone, before any world is made (at a cost that does not
    grow with the replicas): the sweeps, every combination of their values and --keep
    (warpdem/replicas.py), a --keep that has no effect (a scene whose every world writes its USD and
    figures: its run takes no ``figures``), and
    worlds that cannot fit in the devices' or the host's memory (warpdem.scene.check_memory, for the
    largest world any swept value makes; ``devices`` None: the worlds run elsewhere, on a cluster's
    workers, and their memory is not this host's to check)."""
    from .replicas import parse_keep, parse_sweeps, world_params

    if isinstance(replicas, bool) or not isinstance(replicas, int) or replicas < 1:
        return  # refused by name with the worlds (warpdem.replicas.world_params)
    typed = parse_sweeps(sweeps, params)
    combinations = math.prod(len(values) for _, values in typed)
    variants = [params] + [apply_overrides(params, {k: v}) for k, values in typed for v in values]
    sizes = [world_footprint(module, p) for p in variants]
    if devices is not None:
        check_memory(name, max(sizes, key=device_bytes), replicas * combinations, devices)
    world_params(params, 1, typed)  # each combination of the swept values validated (a replica: its seed)
    if keep is not None:
        parse_keep(keep, replicas * combinations)
        if "figures" not in inspect.signature(module.run).parameters:
            raise ConfigError(
                f"--keep {keep}: every world of scene {name} writes its USD and figures (its run takes no "
                "'figures'), so --keep has no effect"
            )


def _duration_key(module, name: str) -> str:
    """The parameter ``--duration`` sets: ``duration``, else ``max_duration``; a scene with neither is
    refused, naming the parameters that set its length instead."""
    fields = {f.name: f for f in dataclasses.fields(module.Params)}
    for key in ("duration", "max_duration"):
        if key in fields:
            return key
    instead = [f for n, f in fields.items() if "duration" in n]
    said = "; ".join(f"{f.name} ({f.metadata.get('help', '')})" for f in instead)
    raise ConfigError(
        f"--duration: scene {name} has no duration parameter; "
        + (
            f"its length is set by {said}: use --set KEY=VALUE"
            if instead
            else f"it runs until its own end condition (python -m warpdem.scenes.{name} --help)"
        )
    )


def run_precision(args) -> str | None:
    """The build a run asks for: --precision, else that of the config.toml (or ensemble.toml) it repeats
    or resumes (a resumed run continues in the build it started in)."""
    recorded = config_data(args).get("precision")
    if args.resume and args.precision and recorded and args.precision != recorded:
        raise ConfigError(f"--precision {args.precision}: the checkpoint was written by the {recorded} build")
    return args.precision or recorded


def _select_precision(args, module, device: str | None) -> None:
    """Run in the build the run asks for (:func:`run_precision`, :func:`warpdem.scene.scene_precision`).
    Another build than this process's restarts the command, which reads --config again: a --config that
    is not a file (a pipe) could not be read twice, and is refused."""
    requested = scene_precision(module, device, run_precision(args))
    if requested not in (None, precision.PRECISION) and args.config and not Path(args.config).is_file():
        raise ConfigError(
            f"--config {args.config} is not a file, and the run restarts in the {requested} build, which reads "
            "it again: write the parameters to a file"
        )
    select_precision(requested, command_line=args.command_line)


def _cmd_info(args) -> int:
    out = Path(args.dir)
    if not out.is_dir():
        raise ConfigError(f"{out} is not a folder")
    cfg = out / "config.toml"
    if cfg.exists():
        print(f"config: {cfg}")
        for k, v in load_toml(cfg).items():
            print(f"  {k} = {v}")
    summary = out / "summary.json"
    if summary.exists():
        print(f"summary: {summary}")
        for k, v in json.loads(summary.read_text()).items():
            print(f"  {k} = {v}")
    for f in sorted(out.iterdir()):
        if f.suffix in (".usd", ".usda", ".usdc"):
            from pxr import Usd

            stage = Usd.Stage.Open(str(f))
            tcps = stage.GetTimeCodesPerSecond()
            frames = int(stage.GetEndTimeCode() - stage.GetStartTimeCode()) + 1
            print(f"usd: {f.name}: {frames} frames, {tcps:g} frames per simulated second")
    if (out / "ensemble.zarr").is_dir():
        from .dataset import describe

        print(describe(out))
    return 0


def _cmd_plot(args) -> int:
    out = Path(args.dir)
    cfg = out / "config.toml"
    if not cfg.exists():
        raise ConfigError(f"{out} holds no config.toml: not a warpdem run folder")
    module, _ = load_scene(read_toml(cfg).get("scene"))
    if not hasattr(module, "plot"):
        raise ConfigError(f"scene {module.__name__} draws no figures")
    for path in module.plot(out):
        print(path)
    return 0


def _cmd_animate(args) -> int:
    from .animate import animate

    print(animate(args.dir, out=args.output, color=args.color, max_frames=args.max_frames))
    return 0


def _animate_after(args, folder: Path) -> None:
    """The animation at the end of a run (unless --no-animation); a failure to draw it is reported,
    the run's results stand."""
    if args.no_animation:
        return
    from .animate import animate

    try:
        path = animate(folder)
        log.info("animation: %s", path)
    except ConfigError as exc:
        log.info("no animation: %s", exc)
    except Exception as exc:  # the run is done; its animation is an extra
        log.warning("animation not written: %s", exc)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="warpdem", description="DEM + pore-fluid solver in NVIDIA Warp")
    sub = ap.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run a scene")
    run.add_argument("scene", nargs="?", help="scene name (see `warpdem list`) or path to a scene script")
    run.add_argument("--duration", type=float, default=None, help="simulated time [s]")
    run.add_argument(
        "--resume",
        default=None,
        metavar="CHECKPOINT",
        help="continue a run from its checkpoint.npz (an ensemble: from its ensemble.toml)",
    )
    run.add_argument(
        "--replicas", type=int, default=None, metavar="M", help="an ensemble: M worlds (seeds seed..seed+M-1) per sweep"
    )
    run.add_argument(
        "--sweep",
        action="append",
        default=[],
        metavar="KEY=V1,V2,...",
        help="an ensemble over these values of a scene parameter (repeatable: every combination)",
    )
    run.add_argument(
        "--keep", default=None, metavar="I,J,...", help="ensemble worlds that write USD and figures (default: 0)"
    )
    run.add_argument(
        "--cluster",
        default=None,
        metavar="ADDRESS",
        help="an ensemble on a Dask cluster: tcp://HOST:PORT, local:N, slurm:FILE.toml or pbs:FILE.toml",
    )
    run.add_argument("--no-animation", action="store_true", help="no animation.mp4 at the end of the run")
    add_common_arguments(run)
    run.set_defaults(func=_cmd_run)
    lst = sub.add_parser("list", help="list the scenes")
    lst.set_defaults(func=_cmd_list)
    info = sub.add_parser("info", help="what a run wrote")
    info.add_argument("dir")
    info.set_defaults(func=_cmd_info)
    anim = sub.add_parser("animate", help="an MP4 (or GIF) of a run or an ensemble, from its USD")
    anim.add_argument("dir")
    anim.add_argument("--color", default="displacement", choices=("displacement", "speed"), help="particle colour")
    anim.add_argument("--output", default=None, help="file to write (default DIR/animation.mp4; .gif for a GIF)")
    anim.add_argument("--max-frames", type=int, default=150, help="output frames drawn at most (every k-th)")
    anim.set_defaults(func=_cmd_animate)
    plot = sub.add_parser("plot", help="re-draw a run's figures from its saved histories")
    plot.add_argument("dir")
    plot.set_defaults(func=_cmd_plot)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    quiet = getattr(args, "quiet", False)
    logging.basicConfig(level=logging.WARNING if quiet else logging.INFO, format="%(levelname)s %(message)s")
    try:
        args.command_line = argv is None  # (a run may restart itself in another build: select_precision)
        return args.func(args)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except SimulationError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except OSError as exc:  # a file that cannot be written (disk full, no permission): named, nothing half-written
        if exc.errno not in WRITE_ERRORS:
            raise
        print(f"error: cannot write {exc.filename or 'a file'}: {exc.strerror}", file=sys.stderr)
        return 2
    except Interrupted as exc:
        print(f"interrupted by {exc}; the checkpoint in the output folder resumes the run", file=sys.stderr)
        return 130
    except KeyboardInterrupt:  # Ctrl-C outside the time loop (deposition set-up, compiling, plotting)
        print(
            "interrupted outside the time loop: the files written so far are kept; a checkpoint.npz in the "
            "output folder, if there is one, resumes the run (warpdem run --resume <it>)",
            file=sys.stderr,
        )
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
