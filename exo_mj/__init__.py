"""exo-mj: MuJoCo testbed for adaptive robust cascade force control of a hydraulic knee exoskeleton."""

__version__ = "0.1.0"


def _quiet_start() -> None:
    """Started as the ``exo-mj`` program (console script, or ``python -m exo_mj.cli``, whose
    ``sys.argv[0]`` is still ``"-m"`` while the package loads): until the command line installs
    its own handlers (exo_mj.signals), a Ctrl-C or SIGTERM during the imports ends the process
    with 130/143 and one line instead of a traceback.  A library import changes nothing."""
    import os
    import signal
    import sys

    if os.path.basename(sys.argv[0] if sys.argv else "") not in ("exo-mj", "-m"):
        return

    def stop(signum, frame):
        sys.stderr.write("exo-mj: interrupted\n")
        os._exit(128 + signum)

    for s in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(s) in (signal.default_int_handler, signal.SIG_DFL):
            signal.signal(s, stop)


_quiet_start()
