"""The OpenMP spin default that the bher command sets before torch loads."""

from __future__ import annotations

import os
import subprocess
import sys

from bher.app.openmp import SPINCOUNT, default_openmp_spin


def test_sets_the_default_unless_the_user_chose() -> None:
    env: dict[str, str] = {}
    default_openmp_spin(env)
    assert env == {"GOMP_SPINCOUNT": SPINCOUNT}
    for users in ({"GOMP_SPINCOUNT": "300000"}, {"OMP_WAIT_POLICY": "PASSIVE"}):
        env = dict(users)
        default_openmp_spin(env)
        assert env == users


def _libgomp_settings(extra: dict[str, str]) -> str:
    """What libgomp reports when torch loads it after the bher command's main has run, in a
    fresh interpreter (OMP_DISPLAY_ENV makes libgomp print its settings to stderr)."""
    code = ("import sys\n"
            "from bher.app.cli import main\n"
            "assert 'torch' not in sys.modules, 'the bher command imports torch at load'\n"
            "main(['--help'])\n"
            "import torch\n"
            "torch.set_num_threads(2)\n"
            "torch.ones(1 << 16).sum()\n")
    env = {k: v for k, v in os.environ.items() if k not in ("GOMP_SPINCOUNT", "OMP_WAIT_POLICY")}
    env |= {"OMP_DISPLAY_ENV": "VERBOSE", **extra}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stderr


def test_libgomp_sees_the_default_when_torch_loads() -> None:
    assert f"GOMP_SPINCOUNT = '{SPINCOUNT}'" in _libgomp_settings({})


def test_a_users_wait_policy_is_kept() -> None:
    settings = _libgomp_settings({"OMP_WAIT_POLICY": "PASSIVE"})
    assert "OMP_WAIT_POLICY = 'PASSIVE'" in settings
    assert f"GOMP_SPINCOUNT = '{SPINCOUNT}'" not in settings
