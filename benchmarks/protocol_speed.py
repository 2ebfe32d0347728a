"""Wall time per quasi-static step and per cycle, and force evaluations per relaxation.

Reads finished (or checkpointed) run folders; with no folder it first runs the quick
preset for 2 cycles into a temporary folder. Figures are for the machine that made the run
(recorded in its header). Reduced units; times in seconds.

    python benchmarks/protocol_speed.py out/quick runs/paper_lite

A "step call" is one jit-compiled quasi-static step of the whole ensemble (rejected and
retried steps included); a relaxation is one member's FIRE run in an accepted step; its
force evaluations are FIRE iterations. Members advance together, so the ensemble's cost
per step is set by its slowest member.
"""

from __future__ import annotations

import sys
import tempfile

import numpy as np


def report(folder) -> dict:
    from jaxgran.results import Results

    r = Results.load(folder)
    h = r.header
    times = np.asarray(h["cycle_wall_time_s"], float)
    calls = np.asarray(h.get("step_calls_per_cycle", [np.nan] * times.size), float)
    its = np.asarray(r.rows["iterations"], float)
    return dict(name=h["config"]["run"]["name"], members=h["members"], n=h["n"],
                cycles=h["cycles_done"], wall=float(times.sum()),
                first=float(times[0]), later=float(times[1:].mean()) if times.size > 1 else
                float("nan"), per_step=(float(times.sum() / np.nansum(calls)) if np.isfinite(calls).any()
                          else float("nan")),
                steps_per_cycle=float(np.nanmean(calls)), relaxations=int(its.size),
                evals_mean=float(its.mean()), evals_median=float(np.median(its)),
                evals_max=int(its.max()), not_converged=h["not_converged"],
                device=h.get("device"), cpus=h.get("cpu_count"))


def main(argv) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    folders = list(argv)
    if not folders:
        from jaxgran.config import Config
        from jaxgran.runner import run

        tmp = tempfile.mkdtemp(prefix="jaxgran_quick_")
        config = Config.from_toml("experiments/quick.toml").replace(
            protocol={"n_cycles": 2}, output={"snapshots": False, "figures": False})
        run(config, tmp)
        folders = [tmp]
    print("| run | members x N | cycles | wall [s] | cycle 1 [s] | later cycles [s] | "
          "step calls / cycle | s / step call | relaxations | force evals / relaxation "
          "(mean, median, max) | not converged |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for folder in folders:
        f = report(folder)
        print(f"| {f['name']} | {f['members']} x {f['n']} | {f['cycles']} | {f['wall']:.0f} | "
              f"{f['first']:.0f} | {f['later']:.1f} | {f['steps_per_cycle']:.1f} | "
              f"{f['per_step']:.2f} | {f['relaxations']} | {f['evals_mean']:.0f}, "
              f"{f['evals_median']:.0f}, {f['evals_max']} | {f['not_converged']} |")
    print(f"\nmachine: {f['device']}, {f['cpus']} CPUs (from the last run's header)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
