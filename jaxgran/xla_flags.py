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
This module imports nothing from JAX.
"""

from __future__ import annotations

import os

__all__ = ["PROCESS_FLAG", "add_process_flag"]

#: What jaxgran appends to ``XLA_FLAGS``.
PROCESS_FLAG = ("--xla_backend_extra_options=xla_cpu_use_multi_output_fusion "
                "--xla_cpu_use_fusion_emitters=false")


def add_process_flag(environ=os.environ) -> None:
    """Append :data:`PROCESS_FLAG` to ``environ["XLA_FLAGS"]`` unless the user's flags
    already set ``xla_backend_extra_options`` or ``xla_cpu_use_fusion_emitters``."""
    flags = environ.get("XLA_FLAGS", "")
    if "xla_backend_extra_options" not in flags and "xla_cpu_use_fusion_emitters" not in flags:
        environ["XLA_FLAGS"] = f"{flags} {PROCESS_FLAG}".strip()
