"""Smoke test and convention check for the LAMMPS reference runner (jaxgran.io.lammps).

1. Builds a slightly compressed packing of ~200 bidisperse disks (diameters 1 and 1.4,
   50/50) in a square box, adds small random velocities and spins, and runs
   ``run_granular`` for 0 and 1000 steps with and without the four frictional walls;
   prints force/torque norms, contact counts, kinetic energies and wall-clock times.
2. Re-implements, in plain numpy, the LAMMPS GRANULAR algorithm as documented in
   docs/lammps.md (hertz + viscoelastic + mindlin + limit_damping, fix wall/gran,
   fix nve/sphere disc) and compares it with LAMMPS step by step. It also runs
   deliberately *wrong* variants of each convention (lever arms, critical normal force,
   the zero-history special case, the wall torque arm) to show that the check can tell
   them apart.

Usage::

    . .venv/bin/activate
    python benchmarks/lammps_smoke.py            # smoke + verification
    python benchmarks/lammps_smoke.py --no-verify

The runner itself uses no jax (importing ``jaxgran`` may load it). LD_LIBRARY_PATH is not
needed: jaxgran.io.lammps preloads the mpich wheel's libmpi.so.12 when the loader cannot
find it. Exit status 0 when every check passes.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from jaxgran.io.lammps import read_data, run_granular, write_data  # noqa: E402

PARAMS = dict(k_n=1.0e5, k_t=0.8e5, gamma_n=50.0, gamma_t=25.0, mu=0.3, dt=1.0e-4)
EPSILON = 1e-10  # gran_sub_mod_tangential.cpp


# --------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------


def _soft_forces(pos, radii, side, iu, ju):
    """Harmonic repulsion between overlapping disks and from the box edges."""
    d = pos[iu] - pos[ju]
    dist = np.linalg.norm(d, axis=1)
    ov = radii[iu] + radii[ju] - dist
    mask = ov > 0
    f = np.zeros_like(pos)
    fij = (ov[mask] / dist[mask])[:, None] * d[mask]
    np.add.at(f, iu[mask], fij)
    np.add.at(f, ju[mask], -fij)
    f += np.maximum(radii[:, None] - pos, 0.0) - np.maximum(pos + radii[:, None] - side, 0.0)
    return f


def make_packing(n=200, packing_fraction=0.86, seed=0, max_iterations=20000):
    """Bidisperse disks on a jittered lattice, compressed, relaxed with soft repulsion.

    Diameters 1 and 1.4 (50/50) on a jittered square lattice filling [0, L]^2 at the given
    packing fraction (above 2D jamming, ~0.84), then relaxed with FIRE on harmonic
    overlaps (walls at the box edges), which leaves small overlaps of a few percent.

    Returns:
      positions (N, 2), radii (N,), box side L.
    """
    rng = np.random.default_rng(seed)
    radii = np.where(rng.random(n) < 0.5, 0.5, 0.7)
    side = np.sqrt(np.sum(np.pi * radii**2) / packing_fraction)
    m = int(np.ceil(np.sqrt(n)))
    grid = np.stack(np.meshgrid(np.arange(m), np.arange(m)), -1).reshape(-1, 2)[:n] + 0.5
    pos = (grid + rng.uniform(-0.1, 0.1, (n, 2))) * (side / m)
    iu, ju = np.triu_indices(n, 1)
    vel = np.zeros_like(pos)
    dt, alpha, n_pos = 0.05, 0.1, 0
    for _ in range(max_iterations):  # FIRE (Bitzek et al. 2006)
        f = _soft_forces(pos, radii, side, iu, ju)
        if np.max(np.abs(f)) < 1e-8:
            break
        if np.sum(f * vel) > 0:
            vel = (1 - alpha) * vel + alpha * np.linalg.norm(vel) * f / np.linalg.norm(f)
            n_pos += 1
            if n_pos > 5:
                dt, alpha = min(1.1 * dt, 0.5), 0.99 * alpha
        else:
            vel[:] = 0.0
            dt, alpha, n_pos = 0.5 * dt, 0.1, 0
        vel += dt * f
        pos += dt * vel
    pos = np.clip(pos, 1e-6, side - 1e-6)
    return pos, radii, side


def count_contacts(pos, radii, box_lo=None, box_hi=None):
    """Number of overlapping disk pairs and of disk-wall overlaps; max relative overlap."""
    iu, ju = np.triu_indices(len(radii), 1)
    dist = np.linalg.norm(pos[iu] - pos[ju], axis=1)
    ov = radii[iu] + radii[ju] - dist
    pairs = int(np.sum(ov > 0))
    max_ov = float(np.max(ov / (2 * np.minimum(radii[iu], radii[ju])), initial=0.0))
    walls = 0
    if box_lo is not None:
        walls = int(np.sum(pos - radii[:, None] < box_lo) + np.sum(pos + radii[:, None] > box_hi))
    return pairs, walls, max_ov


# --------------------------------------------------------------------------------------
# numpy re-implementation of the LAMMPS algorithm (the conventions under test)
# --------------------------------------------------------------------------------------

LAMMPS_CONVENTIONS = dict(
    velocity_arm="radius",        # vtr uses R_i, R_j (granular_model.cpp)
    torque_arm="contact",         # pair torque arms R - delta/2
    fncrit="total_abs",           # Fscrit = mu |Fntot| (Fntot incl. damping, clamped)
    zero_history_zeroes_force=True,  # |h| == 0 and |fs| > Fscrit  ->  fs = 0
    wall_torque_arm="radius",     # fix wall/gran: torque arm R_i
    project_history=True,         # rotate_rescale_vec onto the new tangent plane
    setup_updates_history=False,  # run 0 / setup: history_update = 0
    limit_damping=True,           # Fntot = max(Fne + Fdamp, 0)
)


def _rotate_rescale(h, n):
    """gk_rotate_rescale_vec: project onto the plane normal to n, keep the magnitude."""
    rsht = np.sum(h * n, axis=-1, keepdims=True)
    shrmag = np.linalg.norm(h, axis=-1, keepdims=True)
    p = h - rsht * n
    prjmag = np.linalg.norm(p, axis=-1, keepdims=True)
    return p * np.where(prjmag > 0, shrmag / np.where(prjmag > 0, prjmag, 1.0), 0.0)


def _contact_law(nx, delta, reff, meff, vr, wr, h, update, p, conv, dt):
    """Force on i (P, 2), torque factor -(n x fs)_z (P,), new history, for touching P."""
    x_gammat = p["gamma_t"] / p["gamma_n"]
    vnnr = np.sum(vr * nx, axis=1)
    vt = vr - vnnr[:, None] * nx
    tvec = np.stack([-nx[:, 1], nx[:, 0]], axis=1)   # z x n
    vtr = vt - wr[:, None] * tvec                  # vt - (wr z) x n
    a = np.sqrt(delta * reff)
    fne = p["k_n"] * a * delta
    damp_n = p["gamma_n"] * meff * a
    fntot = fne - damp_n * vnnr
    if conv["limit_damping"]:
        fntot = np.maximum(fntot, 0.0)
    fncrit = np.abs(fntot) if conv["fncrit"] == "total_abs" else fne
    fscrit = p["mu"] * fncrit
    k_scaled = p["k_t"] * a
    damp_t = x_gammat * damp_n
    h = h.copy()
    if update:
        rsht = np.sum(h * nx, axis=1)
        frame = (np.abs(rsht) * k_scaled > EPSILON * fscrit) & conv["project_history"]
        h[frame] = _rotate_rescale(h[frame], nx[frame])
        h = h + dt * vtr
    fdamp = -damp_t[:, None] * vtr
    fs = -k_scaled[:, None] * h + fdamp
    magfs = np.linalg.norm(fs, axis=1)
    slip = magfs > fscrit
    shrmag = np.linalg.norm(h, axis=1)
    resc = slip & ((shrmag != 0.0) | (not conv["zero_history_zeroes_force"]))
    zero = slip & ~resc
    scale = np.where(resc, fscrit / np.where(magfs > 0, magfs, 1.0), 1.0)
    fs = fs * scale[:, None]
    hnew = -(fs - fdamp) / k_scaled[:, None]
    h = np.where(resc[:, None], hnew, h)
    fs[zero] = 0.0
    force = fntot[:, None] * nx + fs
    ncross = nx[:, 0] * fs[:, 1] - nx[:, 1] * fs[:, 0]
    return force, -ncross, h


class Reference:
    """Pair + wall forces and velocity Verlet exactly as LAMMPS orders them."""

    def __init__(self, radii, masses, p, walls, box_lo, box_hi, conv=LAMMPS_CONVENTIONS):
        self.r, self.m, self.p, self.walls = radii, masses, p, walls
        self.lo, self.hi = np.asarray(box_lo, float), np.asarray(box_hi, float)
        self.conv = conv
        n = len(radii)
        self.iu, self.ju = np.triu_indices(n, 1)
        self.h_pair = np.zeros((len(self.iu), 2))
        self.h_wall = np.zeros((2, n, 2))  # one history per atom per wall fix (x, y)

    def forces(self, x, v, w, update):
        p, conv, r, m = self.p, self.conv, self.r, self.m
        iu, ju = self.iu, self.ju
        f = np.zeros_like(x)
        t = np.zeros(len(r))
        dx = x[iu] - x[ju]
        rsq = np.sum(dx * dx, axis=1)
        radsum = r[iu] + r[ju]
        touch = rsq < radsum * radsum
        self.h_pair[~touch] = 0.0
        i, j = iu[touch], ju[touch]
        dist = np.sqrt(rsq[touch])
        nx = dx[touch] / dist[:, None]
        delta = radsum[touch] - dist
        reff = r[i] * r[j] / radsum[touch]
        meff = m[i] * m[j] / (m[i] + m[j])
        if conv["velocity_arm"] == "radius":
            wr = r[i] * w[i] + r[j] * w[j]
        else:
            wr = (r[i] - 0.5 * delta) * w[i] + (r[j] - 0.5 * delta) * w[j]
        force, tq, h = _contact_law(nx, delta, reff, meff, v[i] - v[j], wr,
                                    self.h_pair[touch], update, p, conv, p["dt"])
        self.h_pair[touch] = h
        np.add.at(f, i, force)
        np.add.at(f, j, -force)
        if conv["torque_arm"] == "contact":
            arm_i, arm_j = r[i] - 0.5 * delta, r[j] - 0.5 * delta
        else:
            arm_i, arm_j = r[i], r[j]
        np.add.at(t, i, tq * arm_i)
        np.add.at(t, j, tq * arm_j)
        if self.walls:
            for k in range(2):  # fix wallx then fix wally (post_force order)
                del1 = x[:, k] - self.lo[k]
                del2 = self.hi[k] - x[:, k]
                d = np.where(del1 < del2, del1, -del2)
                touch_w = d * d < r * r
                self.h_wall[k][~touch_w] = 0.0
                idx = np.nonzero(touch_w)[0]
                dvec = np.zeros((len(idx), 2))
                dvec[:, k] = d[idx]
                dist = np.abs(d[idx])
                nx = dvec / dist[:, None]
                delta = r[idx] - dist
                force, tq, h = _contact_law(nx, delta, r[idx], m[idx], v[idx], r[idx] * w[idx],
                                            self.h_wall[k][idx], update, p, conv, p["dt"])
                self.h_wall[k][idx] = h
                f[idx] += force
                arm = r[idx] if conv["wall_torque_arm"] == "radius" else r[idx] - 0.5 * delta
                t[idx] += tq * arm
        return f, t

    def run(self, x, v, w, n_steps, record_every=None):
        dt = self.p["dt"]
        inertia = 0.5 * self.m * self.r**2
        x, v, w = x.copy(), v.copy(), w.copy()
        f, t = self.forces(x, v, w, update=self.conv["setup_updates_history"])  # run 0
        out = {"force0": f.copy(), "torque0": t.copy()}
        rec = [(0, x.copy(), v.copy(), w.copy())]
        for step in range(1, n_steps + 1):
            v += 0.5 * dt * f / self.m[:, None]
            x += dt * v
            w += 0.5 * dt * t / inertia
            f, t = self.forces(x, v, w, update=True)
            v += 0.5 * dt * f / self.m[:, None]
            w += 0.5 * dt * t / inertia
            if record_every and step % record_every == 0:
                rec.append((step, x.copy(), v.copy(), w.copy()))
        out.update(position=x, velocity=v, angular_velocity=w, force=f, torque=t)
        out["record_position"] = np.array([r_[1] for r_ in rec])
        return out


# --------------------------------------------------------------------------------------
# main
# --------------------------------------------------------------------------------------


def _norms(tag, out, key_f, key_t):
    f, t = out[key_f], out[key_t]
    return (f"{tag}: |F|_max={np.max(np.linalg.norm(f, axis=1)):.6e} "
            f"|F|_rms={np.sqrt(np.mean(np.sum(f * f, axis=1))):.6e} "
            f"|sum F|={np.linalg.norm(f.sum(0)):.3e} "
            f"|T|_max={np.max(np.abs(t)):.6e} |T|_rms={np.sqrt(np.mean(t * t)):.6e}")


def _rel(a, b):
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def smoke(pos, radii, vel, om, side, n_steps):
    results = {}
    for walls in (False, True):
        margin = 0.0 if walls else 2.0
        lo, hi = np.array([-margin, -margin]), np.array([side + margin, side + margin])
        label = "walls" if walls else "no walls"
        t0 = time.perf_counter()
        out0 = run_granular(pos, radii, vel, om, lo, hi, n_steps=0, walls=walls, **PARAMS)
        t_setup = time.perf_counter() - t0
        t0 = time.perf_counter()
        out = run_granular(pos, radii, vel, om, lo, hi, n_steps=n_steps, walls=walls,
                           record_every=100, **PARAMS)
        t_run = time.perf_counter() - t0
        results[walls] = (lo, hi, out)
        p0, w0, ov0 = count_contacts(pos, radii, lo if walls else None, hi if walls else None)
        p1, w1, ov1 = count_contacts(out["position"], radii, lo if walls else None,
                                     hi if walls else None)
        ke0 = 0.5 * np.sum(vel**2) + 0.25 * np.sum(radii**2 * om**2)
        ke1 = (0.5 * np.sum(out["velocity"]**2)
               + 0.25 * np.sum(radii**2 * out["angular_velocity"]**2))
        print(f"--- {label}: box [{lo[0]:g}, {hi[0]:.4f}]^2, N={len(radii)}")
        print(f"  run 0      : {t_setup:.3f} s (incl. LAMMPS start-up)")
        print(f"  run {n_steps:<6d} : {t_run:.3f} s (incl. start-up and 100-step snapshots)")
        print("  " + _norms("step 0   ", out0, "force0", "torque0"))
        print("  " + _norms(f"step {n_steps}", out, "force", "torque"))
        print(f"  contacts step 0: {p0} pairs, {w0} wall; max overlap/d = {ov0:.4f}")
        print(f"  contacts step {n_steps}: {p1} pairs, {w1} wall; max overlap/d = {ov1:.4f}")
        print(f"  kinetic energy: {ke0:.6e} -> {ke1:.6e}")
        print(f"  snapshots: steps {out['record_step'][0]}..{out['record_step'][-1]} "
              f"({len(out['record_step'])} frames)")
        assert np.array_equal(out0["force0"], out["force0"]), "run 0 not reproducible"
        plain = run_granular(pos, radii, vel, om, lo, hi, n_steps=n_steps, walls=walls,
                             **PARAMS)
        same = all(np.array_equal(plain[k], out[k]) for k in plain)
        print(f"  snapshot chunks (run K pre no post no) leave the trajectory bit-identical: "
              f"{same}")
        assert same
        if walls:
            pair_sum = np.linalg.norm(np.sum(out["force"] - out["wall_force"], axis=0))
            print(f"  |sum of pair forces| (force - wall_force) = {pair_sum:.2e}, "
                  f"wall contacts carry |sum F| = {np.linalg.norm(out['wall_force'].sum(0)):.3e}")
        assert np.all(np.isfinite(out["position"]))
        print(f"  run completed ({label})")
    return results


def verify(pos, radii, vel, om, results, n_steps):
    print("--- numpy re-implementation of the documented LAMMPS conventions")
    masses = np.ones(len(radii))
    worst = 0.0
    for walls, (lo, hi, out) in results.items():
        ref = Reference(radii, masses, PARAMS, walls, lo, hi).run(pos, vel, om, n_steps, 100)
        errs = {
            "force0": _rel(ref["force0"], out["force0"]),
            "torque0": _rel(ref["torque0"], out["torque0"]),
            "position": _rel(ref["position"], out["position"]),
            "velocity": _rel(ref["velocity"], out["velocity"]),
            "angular_velocity": _rel(ref["angular_velocity"], out["angular_velocity"]),
            "force": _rel(ref["force"], out["force"]),
            "torque": _rel(ref["torque"], out["torque"]),
            "snapshots": _rel(ref["record_position"], out["record_position"]),
        }
        worst = max(worst, *errs.values())
        print(f"  {'walls' if walls else 'no walls'}: max relative deviation "
              + ", ".join(f"{k}={v:.1e}" for k, v in errs.items()))
    lo, hi, _ = results[True]
    random_masses = np.random.default_rng(3).uniform(0.5, 2.0, len(radii))
    out = run_granular(pos, radii, vel, om, lo, hi, n_steps=n_steps, walls=True,
                       masses=random_masses, **PARAMS)
    ref = Reference(radii, random_masses, PARAMS, True, lo, hi).run(pos, vel, om, n_steps)
    errs = {k: _rel(ref[k], out[k]) for k in ("force0", "torque0", "velocity",
                                              "angular_velocity", "force", "torque")}
    worst = max(worst, *errs.values())
    print("  walls, random masses 0.5..2: max relative deviation "
          + ", ".join(f"{k}={v:.1e}" for k, v in errs.items()))
    print("--- wrong conventions must deviate (same 1000-step run with walls)")
    lo, hi, out = results[True]
    variants = {
        "vtr arm R - delta/2": dict(velocity_arm="contact"),
        "pair torque arm R": dict(torque_arm="radius"),
        "Fscrit from elastic Fn only": dict(fncrit="elastic"),
        "no zero-history special case (*)": dict(zero_history_zeroes_force=False),
        "history not projected/rescaled": dict(project_history=False),
        "no limit_damping": dict(limit_damping=False),
        "history advanced during run 0": dict(setup_updates_history=True),
        "wall torque arm R - delta/2": dict(wall_torque_arm="contact"),
    }
    for name, change in variants.items():
        conv = dict(LAMMPS_CONVENTIONS, **change)
        ref = Reference(radii, masses, PARAMS, True, lo, hi, conv).run(pos, vel, om, n_steps)
        e0 = max(_rel(ref["force0"], out["force0"]), _rel(ref["torque0"], out["torque0"]))
        e1 = max(_rel(ref["velocity"], out["velocity"]),
                 _rel(ref["angular_velocity"], out["angular_velocity"]))
        print(f"  {name:32s}: step-0 force/torque {e0:.1e}, final v/omega {e1:.1e}")
    print("  (*) not triggered by this packing; the 2-disk case above exercises it")
    return worst


def zero_history_case():
    """Two disks meeting with a large sliding speed: at run 0 the history is 0 and the
    tangential dashpot alone exceeds mu F_n, so LAMMPS returns F_t = 0 (not mu F_n)."""
    pos = np.array([[2.0, 2.0], [2.0 + 0.99, 2.0]])
    radii = np.array([0.5, 0.5])
    v_t = 40.0
    vel = np.array([[0.0, 0.5 * v_t], [0.0, -0.5 * v_t]])
    om = np.zeros(2)
    out = run_granular(pos, radii, vel, om, [0, 0], [5, 5], n_steps=1, **PARAMS)
    a = np.sqrt(0.01 * 0.25)
    fn = PARAMS["k_n"] * a * 0.01
    dashpot = PARAMS["gamma_t"] * 0.5 * a * v_t
    print(f"--- zero-history special case (2 disks, v_t = {v_t:g}, delta = 0.01)")
    print(f"  F_n = {fn:.6e}, mu F_n = {PARAMS['mu'] * fn:.6e}, "
          f"tangential dashpot alone = {dashpot:.6e}")
    print(f"  LAMMPS force0 on disk 1 = {out['force0'][0]}, torque0 = {out['torque0']}")
    rij = out["position"][0] - out["position"][1]
    n = rij / np.linalg.norm(rij)
    fn1 = out["force"][0] @ n
    ft1 = out["force"][0] @ np.array([-n[1], n[0]])
    print(f"  after 1 step: F_n = {fn1:.6e}, F_t = {ft1:.6e}, mu F_n = {PARAMS['mu'] * fn1:.6e}")
    ok = out["force0"][0, 1] == 0.0 and out["torque0"][0] == 0.0
    ok = ok and abs(abs(ft1) / (PARAMS["mu"] * fn1) - 1) < 1e-12
    print(f"  F_t = 0 at run 0, |F_t| = mu F_n after one step: {ok}")
    return ok


def data_roundtrip(pos, radii, side):
    """write_data -> read_data returns the same arrays; LAMMPS reads the same masses."""
    import tempfile
    rng = np.random.default_rng(1)
    masses = rng.uniform(0.5, 2.0, len(radii))
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "x.data")
        write_data(path, pos, radii, [0, 0], [side, side], masses)
        back = read_data(path)
    ok = (np.array_equal(back["positions"], pos) and np.array_equal(back["radii"], radii)
          and np.max(np.abs(back["masses"] / masses - 1)) < 4e-16)
    print(f"--- write_data/read_data round trip exact (masses to 1 ulp): {ok}")
    return ok


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=200)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--no-verify", action="store_true")
    args = parser.parse_args()

    pos, radii, side = make_packing(args.n, 0.85)
    rng = np.random.default_rng(2)
    vel = rng.normal(0.0, 0.05, (args.n, 2))
    om = rng.normal(0.0, 0.1, args.n)
    print(f"parameters: {PARAMS}")
    results = smoke(pos, radii, vel, om, side, args.steps)
    ok = data_roundtrip(pos, radii, side)
    if not args.no_verify:
        ok = zero_history_case() and ok
        worst = verify(pos, radii, vel, om, results, args.steps)
        print(f"largest deviation, documented conventions vs LAMMPS: {worst:.1e}")
        ok = ok and worst < 1e-9
    print("SMOKE OK" if ok else "SMOKE FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
