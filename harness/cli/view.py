"""`lkfmu view`: a run's recording in the Rerun viewer."""

from pathlib import Path

from lkfmu.errors import LkfmuError


def register(commands) -> None:
    sub = commands.add_parser("view", help="open a run's recording in the Rerun viewer")
    sub.add_argument("run_dir")
    sub.set_defaults(func=cmd_view)


def cmd_view(args) -> int:
    import os
    import shutil
    import subprocess

    recording = Path(args.run_dir) / "run.rrd"
    if not recording.is_file():
        raise LkfmuError(f"{recording}: no recording (was the run made with --no-recording?)")
    viewer = shutil.which("rerun")
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) or viewer is None:
        print(f"no display here{'' if viewer else ' (and no rerun viewer on PATH)'}. On a machine with one:\n"
              f"    rerun {recording}\n"
              f"or serve the web viewer from here and open the URL it prints in a browser:\n"
              f"    rerun --web-viewer {recording}")
        return 0
    return subprocess.call([viewer, str(recording)])
