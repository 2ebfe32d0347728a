"""The package imports lazily: the command line's help and ``config`` never import jax."""

import subprocess
import sys

import pytest

_CHECK = """
import sys
from jaxgran.cli import main
try:
    code = main({argv!r})
except SystemExit as exit:
    code = exit.code
print('jax loaded:', 'jax' in sys.modules, 'exit:', code)
"""


@pytest.mark.parametrize("argv", [["--help"], ["config"], ["run", "--help"]])
def test_help_and_config_do_not_import_jax(argv):
    out = subprocess.run([sys.executable, "-c", _CHECK.format(argv=argv)],
                         capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "jax loaded: False exit: 0", out


def test_python_m_jaxgran_help():
    out = subprocess.run([sys.executable, "-m", "jaxgran", "--help"], capture_output=True,
                         text=True, check=True).stdout
    assert out.startswith("usage: jaxgran") and "analyze" in out


def test_names_load_on_first_use():
    code = ("import sys, jaxgran as jg; before = 'jax' in sys.modules; "
            "import jaxgran.relax.fire; "  # binds the subpackage on jaxgran: must not shadow
            "print(before, jg.relax.__module__, jg.FireConfig.__module__, 'jax' in sys.modules,"
            " sorted(jg.__all__) == sorted(n for n in jg.__all__ if hasattr(jg, n)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["False", "jaxgran.engine", "jaxgran.relax.fire", "True", "True"]
