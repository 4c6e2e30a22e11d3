"""Command line: argument parsing and error reporting only.

    exo-mj run     --experiment set1|set2|set3|set4 [--high fdrc|farc] [--low c1|c2|c3] ... --out DIR
    exo-mj table1  --out DIR [--workers N]
    exo-mj replay  --valve FILE.csv --out DIR
    exo-mj bench   [--json PATH]
    exo-mj sweep   CONFIG.toml --out DIR [--workers N] [--scheduler ADDRESS]
    exo-mj freqresp --loop low|force [--low c1|c2|c3] [--high fdrc|farc] --out DIR
    exo-mj claims  [--runs N] [--duration S] [--workers K | --scheduler ADDRESS] --out DIR
    exo-mj render  RUN_DIR [--out FILE.mp4] [--fps 30] [--width W --height H]
    exo-mj view    [--model PATH] [--experiment setN ...]

Bad input ends with one line ``exo-mj: error: …`` on stderr and exit code 2; a failed
(diverged) run exits 1, one stopped by Ctrl-C 130 and by SIGTERM 143, all after writing their
partial outputs; outputs that could not be written (a full disk) exit 74 (sysexits EX_IOERR).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from . import signals
from .argtypes import gain as _gain
from .argtypes import nonneg_int as _nonneg_int
from .argtypes import pos_float as _pos_float
from .argtypes import pos_int as _pos_int

# Only the standard library above: main() installs the stop-signal handlers before anything
# heavy (numpy, MuJoCo) is imported, so a Ctrl-C during start-up prints no traceback.
EXIT_CODES = {"completed": 0, "failed": 1, "interrupted": 130}
EXIT_WRITE_ERROR = 74  #: sysexits.h EX_IOERR: an output could not be written (full disk, I/O error)


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error message (no usage dump) and exit code 2."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog.split()[0]} --help)\n")


def _add_model(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", type=Path, default=None, help="MJCF file (default: the embedded models/knee_exo.xml)")


def _add_human_model(p: argparse.ArgumentParser, default: str | None = "motion") -> None:
    from .human import HUMAN_MODELS

    p.add_argument(
        "--human-model",
        choices=HUMAN_MODELS,
        default=default,
        help="the human limb: an ideal motion source on the intent (motion, the default) or inertia and a "
        "muscle pulling toward the intent (impedance; models/README.md, 'Human impedance')",
    )


def _add_rerun(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--rrd", type=Path, default=None, help="write the Rerun recording here (default: DIR/run.rrd)")
    g.add_argument("--spawn", action="store_true", help="stream live to a newly spawned Rerun viewer")
    g.add_argument(
        "--connect", metavar="URL", default=None, help="stream live to a running viewer (rerun+http://…/proxy)"
    )
    g.add_argument("--no-rrd", action="store_true", help="no Rerun output")


# -- video and viewer (exo_mj.render, exo_mj.viewer) ------------------------------------------------
def _add_frame_size(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fps", type=_pos_float, default=30.0, help="video frame rate [1/s] (default 30)")
    p.add_argument("--width", type=_pos_int, default=640, help="frame width [px] (default 640)")
    p.add_argument("--height", type=_pos_int, default=480, help="frame height [px] (default 480)")
    p.add_argument("--no-overlay", action="store_true", help="no t and F_hm text in the frames")


def _add_video_option(run: argparse.ArgumentParser) -> None:
    run.add_argument(
        "--video", type=Path, default=None, metavar="FILE.mp4", help="also render the run to an MP4 (extra .[video])"
    )
    _add_frame_size(run)


def _add_render_view(sub) -> None:
    from .experiments import EXPERIMENTS, HIGH_LEVEL_NAMES, HUMAN_MOTIONS, LOW_LEVEL_NAMES

    rd = sub.add_parser("render", help="MP4 of a finished run from its timeseries.csv (offscreen, extra .[video])")
    rd.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="directory of a finished exo-mj run")
    rd.add_argument("--out", type=Path, default=None, help="video file (default RUN_DIR/run.mp4)")
    _add_model(rd)
    _add_frame_size(rd)

    vw = sub.add_parser("view", help="MuJoCo's viewer on an experiment running at real-time pace (needs a display)")
    _add_model(vw)
    vw.add_argument("--experiment", choices=EXPERIMENTS, default="set3")
    vw.add_argument("--high", choices=HIGH_LEVEL_NAMES, default=None, help="high-level force loop (Set2–4)")
    vw.add_argument("--low", choices=LOW_LEVEL_NAMES, default=None, help="low-level motion loop")
    vw.add_argument("--payload-kg", type=float, default=None, help="payload mass [kg] (Set4 default 1.72)")
    vw.add_argument("--duration", type=float, default=None, help="simulated time [s]")
    vw.add_argument("--seed", type=_nonneg_int, default=0)
    vw.add_argument("--human", choices=HUMAN_MOTIONS, default="smooth_random")


def _render(args, run_dir, out, recording: bool = True):
    """exo_mj.render.render_run with the video options of ``render`` and ``run --video``."""
    from .render import render_run

    return render_run(
        run_dir,
        out,
        model_path=args.model,
        fps=args.fps,
        width=args.width,
        height=args.height,
        overlay=not args.no_overlay,
        recording=recording,
    )


def _render_view_command(args) -> int:
    """exo-mj render / exo-mj view; a missing GL backend or display is one line and exit 2."""
    from .render import NoGLBackend
    from .viewer import NoDisplay, view_experiment

    try:
        if args.command == "render":
            out, frames = _render(args, args.run_dir, args.out)
            from .render import video_recording_path

            print(f"{frames} frames -> {out}; Rerun: {video_recording_path(out)}")
            return 0
        from .experiments import configure

        cfg = configure(
            args.experiment,
            high=args.high,
            low=args.low,
            payload_kg=args.payload_kg,
            duration_s=args.duration,
            seed=args.seed,
            human_kind=args.human,
        )
        res = view_experiment(cfg, model_path=args.model)
        print(f"view: {res.status} ({res.message}) after {res.simulated_s:.2f} s simulated in {res.wall_s:.2f} s")
        return 1 if res.status == "failed" else 0
    except (NoGLBackend, NoDisplay) as exc:
        print(f"exo-mj: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2


def _run_video(args, code: int) -> int:
    """``run --video``: render the run just written (also a failed one's partial trajectory);
    a video that cannot be made is one line and exit 2, the run's outputs stay as written."""
    from .render import NoGLBackend, RenderError

    try:
        # the video's Rerun recording beside the MP4, with the run's id, unless the run has none
        out, frames = _render(args, args.out, args.video, recording=not args.no_rrd)
    except (NoGLBackend, RenderError) as exc:
        print(f"exo-mj: error: video not written: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    print(f"video: {frames} frames -> {out}")
    return code


def build_parser() -> argparse.ArgumentParser:
    from .experiments import EXPERIMENTS, HIGH_LEVEL_NAMES, HUMAN_MOTIONS, LOW_LEVEL_NAMES

    ap = _Parser(prog="exo-mj", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)

    run = sub.add_parser("run", help="simulate one experiment (Set1–Set4)")
    run.add_argument("--experiment", required=True, choices=EXPERIMENTS)
    run.add_argument(
        "--high", choices=HIGH_LEVEL_NAMES, default=None, help="high-level force loop (Set2–4; default farc)"
    )
    run.add_argument(
        "--low", choices=LOW_LEVEL_NAMES, default=None, help="low-level motion loop (default: c1 for set2, else c3)"
    )
    _add_model(run)
    run.add_argument("--payload-kg", type=float, default=None, help="payload mass [kg] (Set4 default 1.72)")
    run.add_argument("--duration", type=float, default=None, help="simulated time [s]")
    run.add_argument("--seed", type=_nonneg_int, default=0, help="seed of the human motion and sensor noise")
    run.add_argument(
        "--human", choices=HUMAN_MOTIONS, default="smooth_random", help="human intent of Set2-4 (default smooth_random)"
    )
    run.add_argument(
        "--gain",
        type=_gain,
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="controller override by field name, e.g. k1_per_s=15 or omega_f_rad_s=30 (repeatable)",
    )
    run.add_argument(
        "--sensor",
        type=_gain,
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="sensor setting of exo_mj.params.SensorParams, e.g. encoder_counts_per_rev=1024, "
        "force_noise_nm=0.1, sample_time_s=0.005 (repeatable)",
    )
    run.add_argument(
        "--delay-samples",
        type=_nonneg_int,
        default=0,
        help="valve-command delay in samples (default 0, as the paper's design)",
    )
    run.add_argument("--nominal", type=Path, default=None, help="controller θ̂(0) from `exo-mj identify` (nominal.json)")
    run.add_argument("--out", type=Path, required=True, help="output directory")
    _add_human_model(run)
    _add_rerun(run)
    _add_video_option(run)

    t1 = sub.add_parser("table1", help="reproduce the paper's Table 1 (7 runs, in parallel)")
    _add_model(t1)
    t1.add_argument("--duration", type=float, default=None, help="simulated time per row [s]")
    t1.add_argument("--seed", type=_nonneg_int, default=0)
    t1.add_argument("--workers", type=_pos_int, default=None, help="parallel processes (default: CPU count)")
    t1.add_argument("--nominal", type=Path, default=None, help="controller θ̂(0) from `exo-mj identify` (nominal.json)")
    t1.add_argument("--out", type=Path, required=True)
    _add_human_model(t1)
    t1.add_argument(
        "--seeds",
        type=_pos_int,
        default=1,
        help="run every row over N human-motion seeds (--seed … --seed+N-1), paired; adds each row's mean, sd "
        "and ratio to FDRC+C1 with a 95%% interval (default 1: the single-seed table)",
    )

    idf = sub.add_parser("identify", help="the paper's off-line identification of θ on the simulated rig")
    from . import identify

    identify.add_arguments(idf)

    rp = sub.add_parser("replay", help="open-loop run from a valve command CSV (t_s,u)")
    rp.add_argument("--valve", type=Path, required=True)
    _add_model(rp)
    rp.add_argument("--duration", type=_pos_float, default=None)
    rp.add_argument("--detach-human", action="store_true", help="interface stiffness 0 (no human spring)")
    rp.add_argument("--out", type=Path, required=True)
    _add_rerun(rp)

    sw = sub.add_parser("sweep", help="grid or random parameter sweep into a resumable DIR/results.csv")
    sw.add_argument("config", type=Path, metavar="CONFIG.toml", help="sweep description (see examples/README.md)")
    _add_model(sw)
    sw.add_argument("--out", type=Path, required=True, help="output directory; run again to resume")
    sw.add_argument("--workers", type=int, default=None, help="local processes (default: CPU count)")
    sw.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        default=None,
        help="run on Dask: scheduler address (tcp://host:8786) or scheduler file; pip install -e .[dask]",
    )
    sw.add_argument(
        "--allow-large", action="store_true", help="run a sweep of more than 100000 runs (refused otherwise)"
    )
    sw.add_argument("--nominal", type=Path, default=None, help="controller θ̂(0) from `exo-mj identify` (nominal.json)")
    _add_human_model(sw, default=None)  # None: the sweep file's [sweep] human_model (default motion)

    _add_claims_parser(sub)

    _add_freqresp(sub)

    _add_render_view(sub)

    bn = sub.add_parser("bench", help="measure µs per physics step: raw MuJoCo vs plant vs closed loop")
    _add_model(bn)
    bn.add_argument("--seconds", type=_pos_float, default=2.0, help="simulated seconds per measured run")
    bn.add_argument("--json", type=Path, default=None, help="also write the numbers as JSON")
    _add_bench_precision(bn)
    return ap


def _add_freqresp(sub) -> None:
    from .experiments import HIGH_LEVEL_NAMES, LOW_LEVEL_NAMES
    from .freqresp import LOOPS

    fq = sub.add_parser("freqresp", help="measured frequency response: low-level bandwidth or interaction impedance")
    fq.add_argument("--loop", required=True, choices=LOOPS, help="low: x2d -> q, human detached; force: qdot_h -> F_hm")
    fq.add_argument("--low", choices=LOW_LEVEL_NAMES, default=None, help="one low-level loop (default: all)")
    fq.add_argument(
        "--high", choices=HIGH_LEVEL_NAMES, default=None, help="one force loop, --loop force only (default: both)"
    )
    fq.add_argument("--duration", type=_pos_float, default=None, help="simulated time per loop [s] (default 51.2)")
    fq.add_argument("--seed", type=_nonneg_int, default=0, help="seed of the multisine phases and sensor noise")
    _add_model(fq)
    fq.add_argument("--out", type=Path, required=True, help="output directory")


def _freqresp(args) -> int:
    from .freqresp import run_freqresp

    payload = run_freqresp(
        args.loop,
        args.out,
        low=args.low,
        high=args.high,
        duration_s=args.duration,
        seed=args.seed,
        model_path=args.model,
        progress=lambda name: print(f"freqresp: {name} done", file=sys.stderr, flush=True),
    )
    for r in payload["responses"]:
        print(r["name"], end=": ")
        if args.loop == "low":
            bw = r["bandwidth_rad_s"]
            print(f"-3 dB bandwidth {'above the tones' if bw is None else f'{bw:.3g} rad/s'}", end="")
            print(f" (paper: about {payload['paper_bandwidth_rad_s']:g}), peak {r['peak_magnitude_db']:.1f} dB", end="")
            print(f" at {r['peak_omega_rad_s']:.3g} rad/s", end="")
        else:
            print(f"|F_hm/qdot_h| {r['magnitude'][0]:.3g} N*m*s/rad at {r['omega_rad_s'][0]:.3g} rad/s", end="")
        print(f", min coherence {min(r['coherence']):.3f}; {r['status']}")
    print(f"-> {payload['outputs']['json']}")
    return 0 if all(r["status"] == "completed" for r in payload["responses"]) else 1


def _add_bench_precision(bn) -> None:
    bn.add_argument(
        "--precision",
        action="store_true",
        help="also the work-precision diagram of the physics step (plant vs Radau, Table 1, cost; minutes)",
    )
    bn.add_argument(
        "--precision-duration",
        type=_pos_float,
        default=None,
        help="simulated time per Table 1 row of --precision [s] (default: 40)",
    )
    bn.add_argument(
        "--precision-seeds",
        type=_precision_seeds,
        default=1,
        help="run the Table 1 rows of --precision with human seeds 0..N-1 and judge each step by the largest "
        "change over rows and seeds (default: 1)",
    )
    bn.add_argument("--precision-figure", type=Path, default=None, help="write the work-precision diagram (PNG) here")


def _precision_seeds(text: str) -> int:
    """N for `bench --precision-seeds`: a whole number in [1, 100]."""
    try:
        n = int(text)
    except ValueError:
        n = 0
    if not 1 <= n <= 100:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number of seeds in [1, 100]")
    return n


def _bench_precision(args, out: dict) -> None:
    """Print the work-precision table of ``out`` and write its figure (--precision)."""
    from .precision import MAX_DP_FRAC_PS, MAX_TABLE1_REL_CHANGE, StepResult, plot, table_lines

    results = [StepResult(**r) for r in out["work_precision"]]
    print("\n".join(table_lines(results)))
    dt = out["work_precision_selected_dt_s"]
    print(
        f"largest step with |dP| < {MAX_DP_FRAC_PS:.0%} Ps and Table 1 rows within {MAX_TABLE1_REL_CHANGE:.1%} "
        f"of the finest (human seeds {', '.join(map(str, out['work_precision_table1_seeds']))}): {dt * 1e3:g} ms; "
        f"Table 1 sensitivity floor (1 nrad start change): {out['work_precision_table1_floor']:.2%}"
    )
    floor = out["work_precision_table1_floor"]
    if args.precision_figure is not None and not plot(results, args.precision_figure, floor):
        print("exo-mj: warning: matplotlib is not installed (pip install -e .[plots]); no figure", file=sys.stderr)


def _range(text: str) -> tuple[str, tuple[float, float]]:
    """NAME=LO:HI for `claims --range`."""
    name, sep, rest = text.partition("=")
    lo, sep2, hi = rest.partition(":")
    try:
        if not (sep and sep2 and name):
            raise ValueError
        return name.strip(), (float(lo), float(hi))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not NAME=LO:HI") from None


def _add_claims_parser(sub) -> None:
    cl = sub.add_parser(
        "claims", help="each claim of the paper as a predicate over Latin-hypercube samples of plausible plants"
    )
    _add_model(cl)
    cl.add_argument("--runs", type=_pos_int, default=32, help="number of plant/human samples (default 32)")
    cl.add_argument("--duration", type=_pos_float, default=20.0, help="simulated time per run [s] (default 20)")
    cl.add_argument("--seed", type=_nonneg_int, default=0, help="seed of the Latin hypercube (default 0)")
    cl.add_argument(
        "--claims", default=None, metavar="ID[,ID...]", help="only these claims (default: all; see docs/claims.md)"
    )
    cl.add_argument(
        "--range",
        type=_range,
        action="append",
        default=[],
        metavar="NAME=LO:HI",
        help="replace a sampled quantity's range, e.g. bulk_modulus_pa=6e8:1e9 (repeatable)",
    )
    g = cl.add_mutually_exclusive_group()
    g.add_argument("--workers", type=_pos_int, default=None, help="local processes (default: CPU count)")
    g.add_argument("--scheduler", metavar="ADDRESS", default=None, help="Dask scheduler address or file")
    cl.add_argument("--out", type=Path, required=True, help="output directory; run again to resume")


def _run_claims(args) -> int:
    from .claims import run_claims

    ids = None if args.claims is None else [c.strip() for c in args.claims.split(",")]
    res = run_claims(
        args.out,
        runs=args.runs,
        duration_s=args.duration,
        seed=args.seed,
        claim_ids=ids,
        ranges=dict(args.range),
        model_path=args.model,
        workers=args.workers,
        scheduler=args.scheduler,
    )
    print((Path(args.out) / "claims.md").read_text())
    return 0 if res["complete"] else 1


def _sink(args):
    from .runner import RerunSink

    return RerunSink(rrd_path=args.rrd, spawn=args.spawn, connect_url=args.connect, enabled=not args.no_rrd)


def _sensors(pairs: list[tuple[str, float]]):
    from dataclasses import fields

    from .params import ParameterError, SensorParams

    valid = {f.name for f in fields(SensorParams)}
    unknown = sorted({k for k, _ in pairs} - valid)
    if unknown:
        raise ParameterError(f"unknown sensor setting(s) {unknown}; valid: {sorted(valid)}")
    values = {k: (int(v) if k == "encoder_counts_per_rev" and v == int(v) else v) for k, v in pairs}
    return SensorParams(**values)


def _report(result: dict) -> int:
    if "write_error" in result["outputs"]:
        print(f"exo-mj: error: {result['outputs']['write_error']} (result.json says failed)", file=sys.stderr)
        return EXIT_WRITE_ERROR
    m = result["metrics"]
    print(
        f"{result['status']}: f_hm_nrms = {m['f_hm_nrms']:.4g} N*m*s/rad, f_hm_rms = {m['f_hm_rms']:.4g} N*m, "
        f"track_err_rms = {m['track_err_rms_rad']:.3g} rad -> {result['outputs']['timeseries']}"
    )
    for w in result.get("warnings", []):
        print(f"exo-mj: warning: {w}", file=sys.stderr)
    if result["status"] != "completed":
        print(f"exo-mj: {result['status']}: {result['message']} (partial outputs written)", file=sys.stderr)
    if result["status"] == "interrupted":
        return signals.stop_exit_code()
    return EXIT_CODES[result["status"]]


def _nominal(path: Path | None):
    """The identified θ̂(0) of a nominal.json (checked; one-line ParameterError), or None."""
    if path is None:
        return None
    from .identify import load_nominal

    return load_nominal(path)


def _sweep_human_model(cfg, human_model: str | None):
    """The sweep with ``--human-model`` applied (None: as the sweep file says)."""
    import dataclasses

    return cfg if human_model is None else dataclasses.replace(cfg, human_model=human_model)


def main(argv: list[str] | None = None) -> int:
    """The command line.  SIGINT and SIGTERM stop every command the same way (exo_mj.signals);
    called as a program (``argv`` None), a stop request after the command has finished ends
    the process at once with the command's exit code."""
    code = 2
    started: list[argparse.Namespace] = []
    try:
        with signals.handled():
            try:
                code = _main(argv, started)
            except Exception as exc:
                if signals.caused_by_interrupt(exc):  # e.g. an extension's ImportError("initialization failed")
                    raise KeyboardInterrupt from None
                raise
    except KeyboardInterrupt:
        with signals.deferred():
            print("exo-mj: interrupted", file=sys.stderr)
            out = started[0].out if started else None
            if started and started[0].command not in ("run", "replay"):
                out = None
            elif not started:  # stopped while the parser was built: read the two words it needs
                out = _run_out_of(sys.argv[1:] if argv is None else argv)
            if out is not None:
                _mark_interrupted(Path(out))
        code = signals.stop_exit_code()
    except SystemExit as exc:  # argparse: --help, or a bad argument (exit 2)
        code = exc.code if isinstance(exc.code, int) else 2
        if argv is not None:
            raise
    if argv is None:
        signals.exit_on_stop(code)
        if code > 128:
            # Stopped by a signal; the files are complete and fsync'ed.  Run the exit handlers
            # (multiprocessing's clean-up of its semaphores among them) and leave with the code:
            # a Ctrl-C that landed in an extension module's start-up code makes CPython re-kill
            # itself with SIGINT at a normal exit (status -2) even though it was handled.
            import atexit

            try:
                atexit._run_exitfuncs()
            finally:
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(code)
    return code


def _run_out_of(argv: list[str]) -> str | None:
    """``--out`` of a ``run`` or ``replay`` command line, read without argparse (None if none)."""
    if not argv or argv[0] not in ("run", "replay"):
        return None
    for i, a in enumerate(argv):
        if a == "--out" and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith("--out="):
            return a.split("=", 1)[1]
    return None


def _mark_interrupted(out: Path) -> None:
    """After a stop request that came before the run's outputs were started (during imports or
    set-up): if DIR exists and holds an older run, replace its result.json by one that says
    ``interrupted`` and remove its other files, as the run itself would have done.  Standard
    library only (the heavy modules may be what was being imported)."""
    import os
    import tempfile
    import time

    if not out.is_dir():
        return
    result = out / "result.json"
    try:
        import fcntl

        fd = os.open(out / ".exo_mj.lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            return  # another command writes there: not ours to touch
        try:
            try:
                if json.loads(result.read_text()).get("run", {}).get("pid") == os.getpid():
                    return  # the run's own transaction already wrote its status
            except (OSError, ValueError, AttributeError):
                pass
            doc = {
                "schema": "exo_mj.result/1",
                "status": "interrupted",
                "message": "stopped before the run started; the files of the run that was here before were removed",
                "run": {"pid": os.getpid(), "stopped_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())},
            }
            tmp = tempfile.NamedTemporaryFile("w", dir=out, prefix=".result.json.", suffix=".tmp", delete=False)
            with tmp:
                json.dump(doc, tmp, indent=2, sort_keys=True)
            os.chmod(tmp.name, 0o644)
            os.replace(tmp.name, result)
            for name in ("timeseries.csv", "run.rrd"):
                (out / name).unlink(missing_ok=True)
        finally:
            os.close(fd)
    except (ImportError, OSError):
        return


def _main(argv: list[str] | None, started: list[argparse.Namespace]) -> int:
    args = build_parser().parse_args(argv)
    started.append(args)
    from .model import ModelError
    from .parallel import ClusterError
    from .params import ParameterError
    from .runner import OutputError, OutputWriteError

    try:
        if args.command == "run":
            from .experiments import configure
            from .runner import run_experiment, stderr_progress

            cfg = configure(
                args.experiment,
                high=args.high,
                low=args.low,
                payload_kg=args.payload_kg,
                duration_s=args.duration,
                seed=args.seed,
                human_kind=args.human,
                human_model=args.human_model,
            )
            res = run_experiment(
                cfg,
                out_dir=args.out,
                model_path=args.model,
                sink=_sink(args),
                gains=dict(args.gain),
                sensors=_sensors(args.sensor),
                delay_samples=args.delay_samples,
                progress=stderr_progress(f"{cfg.experiment}"),
                nominal=_nominal(args.nominal),
            )
            code = _report(res)
            return _run_video(args, code) if args.video is not None else code
        if args.command == "replay":
            from .runner import run_replay

            return _report(
                run_replay(
                    args.valve,
                    out_dir=args.out,
                    model_path=args.model,
                    duration_s=args.duration,
                    sink=_sink(args),
                    detach_human=args.detach_human,
                )
            )
        if args.command == "table1":
            from .table1 import run_table1

            table = run_table1(
                args.out,
                model_path=args.model,
                duration_s=args.duration,
                seed=args.seed,
                workers=args.workers,
                nominal=_nominal(args.nominal),
                human_model=args.human_model,
                seeds=args.seeds,
            )
            print((Path(args.out) / "table1.md").read_text())
            return 0 if all(r["status"] == "completed" for r in table["rows"]) else 1
        if args.command == "identify":
            from .identify import main as identify_main

            return identify_main(args)
        if args.command == "sweep":
            from .sweep import load_sweep, run_sweep

            res = run_sweep(
                _sweep_human_model(load_sweep(args.config), args.human_model),
                args.out,
                model_path=args.model,
                workers=args.workers,
                scheduler=args.scheduler,
                nominal=_nominal(args.nominal),
                allow_large=args.allow_large,
            )
            print(res.summary())
            return res.exit_code
        if args.command == "freqresp":
            return _freqresp(args)
        if args.command == "claims":
            return _run_claims(args)
        if args.command in ("render", "view"):
            return _render_view_command(args)
        if args.command == "bench":
            from .bench import run_bench, target_lines
            from .runner import prepare_out_dir

            if args.json:
                _check_json_path(args.json)
                prepare_out_dir(args.json.resolve().parent)
            out = run_bench(
                model_path=args.model,
                seconds=args.seconds,
                precision=args.precision,
                precision_duration_s=args.precision_duration,
                precision_seeds=args.precision_seeds,
            )
            width = max(map(len, out))
            for k, v in out.items():
                if k == "work_precision":
                    continue  # a table, printed by _bench_precision
                print(f"{k:>{width}s}: {v:.4g}" if isinstance(v, float) else f"{k:>{width}s}: {v}")
            for line in target_lines(out):
                print(line)
            if args.precision:
                _bench_precision(args, out)
            if args.json:
                from .files import atomic_write_text

                atomic_write_text(args.json, json.dumps(out, indent=2, sort_keys=True))
            return 0
    except OutputWriteError as exc:
        print(f"exo-mj: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_WRITE_ERROR
    except ClusterError as exc:
        print(f"exo-mj: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1
    except (ModelError, ParameterError, OutputError, ValueError) as exc:  # ValueError: bad controller override
        if signals.caused_by_interrupt(exc):  # a stop request that a library turned into its own error
            raise KeyboardInterrupt from None
        print(f"exo-mj: error: {' '.join(str(exc).split())}", file=sys.stderr)  # one line
        return 2
    return 2  # pragma: no cover - argparse guarantees a command


def _check_json_path(path: Path) -> None:
    """``bench --json PATH`` must name a file, checked before the bench runs."""
    from .runner import OutputError

    if path.is_dir():
        raise OutputError(f"--json {path} is a directory; give a file path, e.g. {path / 'bench.json'}")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
