"""Which devices a training run uses (``[run].devices``, ``jaxgran.sharding.run_devices``)
and the one-device-per-core flag of the command line (``jaxgran.xla_flags``)."""

import pytest

from jaxgran.config import Config
from jaxgran.digest import resume_mismatch
from jaxgran.sharding import run_devices
from jaxgran.xla_flags import add_cpu_devices, usable_cores

CORES = ["cpu0", "cpu1"]  # stand-ins: run_devices only counts and slices


@pytest.mark.parametrize("members, requested, expected", [
    (4, 0, 2), (10, 0, 2), (5, 0, 1), (4, 1, 1), (4, 2, 2), (4, 3, 2), (1, 0, 1)])
def test_a_fresh_run_takes_the_devices_that_divide_its_members(members, requested, expected):
    devices, note = run_devices(members, requested, None, CORES)
    assert devices == CORES[:expected] and note is None


def test_a_resume_keeps_the_count_it_started_with():
    # started on one device: stays on one, although [run].devices = 0 would take two
    assert run_devices(4, 0, 1, CORES) == (CORES[:1], None)
    assert run_devices(4, 1, 2, CORES) == (CORES, None)
    # started on two, resumed where there is one: goes on, and says what that costs
    devices, note = run_devices(4, 0, 2, CORES[:1])
    assert devices == CORES[:1]
    assert "started on 2 devices and resumes on 1" in note
    assert "xla_force_host_platform_device_count=2" in note


def test_the_device_count_does_not_block_a_resume():
    # the count is chosen per process (and kept from the header): [run].devices may differ
    before = Config.from_dict({"run": {"devices": 1}})
    header = {"config": before.to_dict()}
    assert resume_mismatch(header, Config()) is None
    assert Config().run.devices == 0
    assert "[run].members" in resume_mismatch(header, Config.from_dict({"run": {"members": 6}}))


def test_the_command_line_asks_for_one_cpu_device_per_core():
    environ = {}
    add_cpu_devices(environ)
    assert environ["XLA_FLAGS"] == f"--xla_force_host_platform_device_count={usable_cores()}"
    mine = {"XLA_FLAGS": "--xla_force_host_platform_device_count=1 --xla_cpu_max_isa=AVX"}
    add_cpu_devices(mine)  # a user's own count wins
    assert mine["XLA_FLAGS"] == "--xla_force_host_platform_device_count=1 --xla_cpu_max_isa=AVX"
    other = {"XLA_FLAGS": "--xla_cpu_max_isa=AVX"}
    add_cpu_devices(other, 3)
    assert other["XLA_FLAGS"] == "--xla_cpu_max_isa=AVX --xla_force_host_platform_device_count=3"
