"""The XLA flags jaxgran adds to the process's ``XLA_FLAGS`` when it is imported.

XLA:CPU can merge sibling loop fusions that read the same inputs into one multi-output
fusion (``xla_cpu_use_multi_output_fusion``, off by default). The contact law feeds
several consumers (the pair-end forces, the torques, the new histories, the dissipation
tallies, FIRE's sums), and without the merge XLA:CPU gives each consumer its own copy of
the law, recomputed from the gathered inputs. With it the law runs once per evaluation.
Measured (docs/performance.md section 3a, one core): an in-flight FIRE iteration of 10 x
256 disks 1.55 -> 0.82 ms and of 10 x 1024 disks 5.91 -> 3.18 ms, together with the
per-program option of :mod:`jaxgran.compiler`.

The flag is a backend "extra option", a map that only ``XLA_FLAGS`` can set, and XLA reads
``XLA_FLAGS`` once, when JAX first starts a backend. So ``import jaxgran`` before the
first JAX computation of the process; :func:`jaxgran.compiler.multi_output_fusion_active`
says whether it took effect. The merged fusions make XLA:CPU's MLIR fusion emitters abort
some compilations (a failed check in their indexing maps, jax 0.10.2: jaxgran's in-flight
loop, and ``jax.scipy``'s GMRES in the implicit adjoint), so the same flags also select the
elemental emitter for every program of the process (``xla_cpu_use_fusion_emitters=false``,
which :mod:`jaxgran.compiler` also sets per program). A user's ``XLA_FLAGS`` that already
names ``xla_backend_extra_options`` or ``xla_cpu_use_fusion_emitters`` is left as it is.

The command line also makes one XLA:CPU device of every core the process may use
(:func:`add_cpu_devices`), so that ``[run].devices = 0`` (the default) spreads an
ensemble's members over the cores (each device runs its own chunk loop,
:func:`jaxgran.protocol.drive.drive`): on the 2-core machine the main job trained in 25 s
on two devices against 38 s on one with two threads (docs/performance.md 5). A library user who wants that sets the same ``XLA_FLAGS`` before
starting JAX. This module imports nothing from JAX.
"""

from __future__ import annotations

import os

__all__ = ["PROCESS_FLAG", "add_process_flag", "add_cpu_devices", "usable_cores"]

#: What jaxgran appends to ``XLA_FLAGS``.
PROCESS_FLAG = ("--xla_backend_extra_options=xla_cpu_use_multi_output_fusion "
                "--xla_cpu_use_fusion_emitters=false")


def add_process_flag(environ=os.environ) -> None:
    """Append :data:`PROCESS_FLAG` to ``environ["XLA_FLAGS"]`` unless the user's flags
    already set ``xla_backend_extra_options`` or ``xla_cpu_use_fusion_emitters``."""
    flags = environ.get("XLA_FLAGS", "")
    if "xla_backend_extra_options" not in flags and "xla_cpu_use_fusion_emitters" not in flags:
        environ["XLA_FLAGS"] = f"{flags} {PROCESS_FLAG}".strip()


#: The XLA flag that sets the number of XLA:CPU devices.
DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # no affinity on this platform
        return max(1, os.cpu_count() or 1)


def add_cpu_devices(environ=os.environ, count: int | None = None) -> None:
    """Append ``--xla_force_host_platform_device_count=count`` (default: the usable cores)
    to ``environ["XLA_FLAGS"]`` unless the user's flags already name it. It takes effect only
    if JAX has not started a backend yet; it does not change the GPUs a process sees."""
    flags = environ.get("XLA_FLAGS", "")
    if DEVICE_COUNT_FLAG.lstrip("-") not in flags:
        count = usable_cores() if count is None else count
        environ["XLA_FLAGS"] = f"{flags} {DEVICE_COUNT_FLAG}={count}".strip()
