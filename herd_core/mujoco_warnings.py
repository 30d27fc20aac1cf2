"""Where MuJoCo's own warnings go in herd's processes.

MuJoCo prints its warnings from C to stderr and appends them to ``MUJOCO_LOG.TXT`` in the
working folder. Building an assembly raises one harmless warning per attached part (the empty
name prefix of :func:`herd_core.assembly.targets.attach_unprefixed`), so without this every
herd command printed five copies and left a log file in the user's folder.

The handler is process-wide, so library code never installs it; the entry points do (the
``herd`` CLI, the viewer, ``herd record``, the demonstration tools and the sampler's worker
processes). The known-harmless message is dropped; every other one becomes a Python
``RuntimeWarning``, which the process's warning filters show (once per message by default)
or turn into errors.
"""

from __future__ import annotations

import warnings

import mujoco

HARMLESS = ("Attaching a spec with an empty prefix",)


def _on_warning(message: str) -> None:
    if message.startswith(HARMLESS):
        return
    warnings.warn(f"MuJoCo: {message}", RuntimeWarning, stacklevel=2)


def route_mujoco_warnings() -> None:
    """Send MuJoCo's warnings of this process through Python's ``warnings`` (see above)."""
    mujoco.set_mju_user_warning(_on_warning)
