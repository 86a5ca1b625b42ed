"""The CLI as a user runs it: a subprocess of ``python -m flashdrive_train``."""

import os
import subprocess
import sys


def cli(*args, cwd=None, env=None, timeout=180):
    return subprocess.run(
        [sys.executable, "-m", "flashdrive_train", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=timeout,
        env=None if env is None else {**os.environ, **env},
    )
