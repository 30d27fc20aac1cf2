"""MuJoCo's warnings in herd's processes: the assembly's harmless one is dropped, others become
Python warnings, and no command leaves MUJOCO_LOG.TXT in the user's folder."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from herd_core.mujoco_warnings import route_mujoco_warnings

REPO = Path(__file__).resolve().parent.parent
FREE_BODY = """
<mujoco><worldbody><body><freejoint/><geom size="0.1"/></body></worldbody></mujoco>
"""


def test_other_warnings_become_python_warnings():
    model = mujoco.MjModel.from_xml_string(FREE_BODY)
    data = mujoco.MjData(model)
    data.qpos[0] = np.nan
    before = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(None)
    route_mujoco_warnings()
    try:
        with pytest.warns(RuntimeWarning, match="MuJoCo: Nan, Inf or huge value in QPOS"):
            mujoco.mj_step(model, data)
    finally:
        mujoco.set_mju_user_warning(before)


def test_a_command_prints_no_assembly_warning_and_leaves_no_log(tmp_path):
    out = subprocess.run([sys.executable, "-m", "herd_core.cli", "export", "--task", "door",
                          "--robot", "sawyer", "--alpha", "0.5", "--out", "f.xml"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=300,
                         env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert out.returncode == 0, out.stderr
    assert "empty prefix" not in out.stderr and out.stderr.strip() == ""
    assert (tmp_path / "f.xml").is_file() and not (tmp_path / "MUJOCO_LOG.TXT").exists()
