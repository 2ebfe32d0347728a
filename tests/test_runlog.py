"""``DIR/run.log``: the terminal's lines of ``jaxgran run``, and the configuration."""

import tomllib

import pytest

from conftest import TINY_RUN
from jaxgran.cli import main, persistent_compilation_cache
from jaxgran.errors import ConfigError
from jaxgran.runlog import CONFIG_END, run_log, toml_text


def _blocks(log: str) -> list[str]:
    return [b for b in log.split("=== ") if b]


def test_a_run_and_its_resume_each_leave_a_block_with_the_configuration(tmp_path, capsys):
    toml = tmp_path / "tiny.toml"
    toml.write_text(toml_text(TINY_RUN.to_dict()))
    out = tmp_path / "out"
    assert main(["run", str(toml), "--out", str(out), "--cycles", "1"]) == 0
    assert main(["run", str(toml), "--out", str(out)]) == 0  # resumed to 2 cycles
    shown = capsys.readouterr()
    log = (out / "run.log").read_text()
    first, second = _blocks(log)
    for block, cycles in ((first, 1), (second, 2)):
        assert "--out" in block.splitlines()[0]
        config = tomllib.loads(block.split("\n", 2)[2].split(CONFIG_END)[0])
        assert config["protocol"]["n_cycles"] == cycles
        assert config["packing"] == {k: v for k, v in TINY_RUN.to_dict()["packing"].items()
                                     if v is not None}
        assert "done: " in block and "fit A_n" in block   # stderr and stdout both
    assert "cycle 1/1 done in" in first and "resuming" not in first
    assert "resuming" in second and "cycle 2/2 done in" in second
    # what the terminal showed is in the log, line for line
    for line in (shown.err + shown.out).splitlines():
        assert line in log, line


def test_the_error_that_ends_a_command_is_the_last_line(tmp_path):
    with pytest.raises(ConfigError):
        with run_log(tmp_path, TINY_RUN, ["jaxgran", "run", "x.toml"]):
            print("working")
            raise ConfigError("[relax].dt = 2 is above the bound: lower it")
    lines = (tmp_path / "run.log").read_text().splitlines()
    assert "working" in lines
    assert lines[-1] == ("stopped: ConfigError: [relax].dt = 2 is above the bound: "
                         "lower it")


def test_the_python_api_logs_too(trained_run):
    log = (trained_run.folder / "run.log").read_text()
    assert log.startswith("=== ") and "jaxgran.run" in log.splitlines()[0]
    config = tomllib.loads(log.split("\n", 2)[2].split(CONFIG_END)[0])
    assert config["run"]["name"] == trained_run.config.run.name


@pytest.mark.integration
def test_the_command_keeps_its_compiled_programs_on_disk(tmp_path):
    import os
    import subprocess
    import sys

    toml = tmp_path / "tiny.toml"
    toml.write_text(toml_text(TINY_RUN.to_dict()))
    env = {k: v for k, v in os.environ.items()
           if k not in ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS")}
    env["JAXGRAN_CACHE"] = str(tmp_path / "xla")
    out = subprocess.run([sys.executable, "-m", "jaxgran", "run", str(toml), "--out",
                          str(tmp_path / "out"), "--cycles", "1", "--quiet"],
                         capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr
    assert any((tmp_path / "xla").iterdir())


class _Recorder:
    """Stands in for ``jax`` and records what the command would configure."""

    def __init__(self):
        self.config = self
        self.updates = {}

    def update(self, key, value):
        self.updates[key] = value


@pytest.mark.parametrize("setting", ["off", "0", "false", "no", ""])
def test_jaxgran_cache_off_configures_no_folder(setting, monkeypatch):
    # The on path is the subprocess run above; the off words leave jax untouched, so no
    # program is written anywhere (a second full run only to see an absent folder would
    # cost CI a minute and a half).
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setenv("JAXGRAN_CACHE", setting)
    fake = _Recorder()
    persistent_compilation_cache(fake)
    assert fake.updates == {}
    monkeypatch.setenv("JAXGRAN_CACHE", "/somewhere/xla")
    persistent_compilation_cache(fake)
    assert fake.updates["jax_compilation_cache_dir"] == "/somewhere/xla"
