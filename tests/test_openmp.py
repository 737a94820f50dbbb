"""The OpenMP spin default that the bher command sets before torch loads."""

from __future__ import annotations

import os
import subprocess
import sys

from bher.common.app.openmp import SPINCOUNT, default_openmp_spin


def test_sets_the_default_and_keeps_a_users_value() -> None:
    env: dict[str, str] = {}
    default_openmp_spin(env)
    assert env == {"GOMP_SPINCOUNT": SPINCOUNT}
    env = {"GOMP_SPINCOUNT": "300000"}
    default_openmp_spin(env)
    assert env == {"GOMP_SPINCOUNT": "300000"}


def test_the_bher_command_sets_it_before_torch_is_imported() -> None:
    # In a fresh interpreter: importing the command's module must not load torch, and its
    # main sets the variable that libgomp reads when torch loads it.
    code = ("import os, sys\n"
            "from bher.common.app.cli import main\n"
            "assert 'torch' not in sys.modules, 'the bher command imports torch at load'\n"
            "main(['--help'])\n"
            "print(os.environ['GOMP_SPINCOUNT'])\n")
    env = {k: v for k, v in os.environ.items() if k != "GOMP_SPINCOUNT"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines()[-1] == SPINCOUNT
    assert default_openmp_spin({}) == ("torch" not in sys.modules)
