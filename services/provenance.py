"""What software made a recording: ecopilot's version and the git commit of its checkout.

Used by ``ecopilot session`` (START_TRIAL's ``software_version`` and ``git_commit``) and by the
in-process virtual study, so both say the same of the same checkout.
"""

from __future__ import annotations

import functools
import subprocess
from pathlib import Path

from . import __version__

ROOT = Path(__file__).resolve().parents[1]


def git_commit(root: Path = ROOT) -> str:
    """``<sha>`` (``+dirty`` if tracked files changed) of the software's tree, or ``unknown``.

    Parameters
    ----------
    root : the checkout (default: this software's).

    Returns
    -------
    str : the commit, ``<sha>+dirty``, or ``"unknown"`` (no git, not a checkout).
    """
    try:
        sha = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=10)
        if sha.returncode != 0:
            return "unknown"
        st = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                            capture_output=True, text=True, timeout=10)
        return sha.stdout.strip() + ("+dirty" if st.returncode == 0 and st.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


@functools.lru_cache(maxsize=1)
def _software() -> tuple[str, str]:
    return __version__, git_commit()


def software() -> dict:
    """``{"software_version": ..., "git_commit": ...}`` of this software, asked of git once per
    process (a virtual study writes many trials).

    Returns
    -------
    dict : ecopilot's version string and :func:`git_commit`.
    """
    version, commit = _software()
    return {"software_version": version, "git_commit": commit}
