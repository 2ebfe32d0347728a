"""Recover contact parameters from a target P–Φ loop, by gradients (optax) or without.

The target is a loop along a prescribed wall path: the wall displacement of each
quasi-static step and the pressure reached there. It comes from a run's rows
(:func:`target_from_rows`; e.g. a run with hidden parameters), or from a CSV of Φ and P
(:func:`target_from_csv`; a LAMMPS run or a measured loop), whose Φ sequence fixes the wall
path. A candidate parameter set replays the same path
(:func:`jaxgran.gradients.forward.replay`) from the same starting configuration, and the
loss is the mean squared pressure difference over the loop's steps in units of P_max:

    L(theta) = mean_k ((P_k(theta) - P_k^target) / P_max)^2 .

Its gradient comes from forward mode through the replay (``jax.jacfwd``: one tangent per
fitted parameter, FIRE iterations and histories differentiated). Parameters are fitted in
log space (positive, and of very different sizes); k_t' follows k_n' at the run's ratio
unless it is fitted itself. :func:`calibrate` runs ``optax.adam``; :func:`nelder_mead`
is the derivative-free baseline (``scipy.optimize``, which every JAX install carries) on
the same budget of loop replays. Reduced units.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxgran.compiler import jit
from jaxgran import status as st
from jaxgran.pytrees import replace
from jaxgran.gradients.forward import replay, with_room


@dataclasses.dataclass(frozen=True)
class LoopTarget:
    """A loop to fit: per quasi-static step the wall displacement and the target P.

    Attributes:
      displacement: (S,) inward displacement of each x wall per step.
      phi, pressure: (S,) the target's packing fraction and pressure after each step.
      p_max: pressure scale of the loss.
      source: where it came from (written into the report).
      pressure_definition: which stress ``pressure`` is of: ``"pairs"`` (a jaxgran run's
        default) or ``"pairs+walls"`` (wall loads, as LAMMPS's): the replay is compared
        in the same one (:func:`~jaxgran.stress.observed_pressure`).
    """

    displacement: np.ndarray
    phi: np.ndarray
    pressure: np.ndarray
    p_max: float
    source: str = ""
    pressure_definition: str = "pairs"


def target_from_rows(rows: dict, member: int, cycles, p_max: float, source: str = "run",
                     pressure_definition: str = "pairs"):
    """The steps of ``cycles`` (n from 1, as ``rows["cycle"]``) of one member of a run's rows (``[protocol].
    pressure`` of the run: ``pressure_definition``)."""
    sel = (np.asarray(rows["member"]) == member) & np.isin(np.asarray(rows["cycle"]), cycles)
    if not sel.any():
        raise ValueError(f"no rows of member {member} in cycles {cycles}")
    return LoopTarget(displacement=np.asarray(rows["displacement"])[sel],
                      phi=np.asarray(rows["phi"])[sel],
                      pressure=np.asarray(rows["pressure"])[sel], p_max=float(p_max),
                      source=source, pressure_definition=pressure_definition)


def save_csv(target: LoopTarget, path) -> None:
    """Write ``phi,pressure`` rows (reduced units) with a comment header."""
    np.savetxt(path, np.column_stack([target.phi, target.pressure]), delimiter=",",
               header=f"phi,pressure  (reduced units; p_max = {target.p_max}; pressure of "
                      f"{target.pressure_definition}; source: {target.source})",
               comments="# ")


def target_from_csv(path, *, disk_area: float, lengths, p_max: float,
                    pressure_definition: str = "pairs") -> LoopTarget:
    """A loop from a CSV of ``phi,pressure`` rows, starting from a box of ``lengths``
    (``pressure_definition``: as for :class:`LoopTarget`).

    The wall path is the one whose packing fractions are the CSV's: L_x = disk_area /
    (phi L_y), each x wall moving by half the change of L_x.
    """
    data = np.loadtxt(path, delimiter=",", comments="#", ndmin=2)
    if data.shape[1] < 2:
        raise ValueError(f"{path}: need two columns phi,pressure; got {data.shape[1]}")
    phi, p = data[:, 0], data[:, 1]
    if not np.all((phi > 0) & (phi < 1)):
        raise ValueError(f"{path}: packing fractions must lie in (0, 1)")
    length_x = disk_area / (phi * float(lengths[1]))
    previous = np.concatenate([[float(lengths[0])], length_x[:-1]])
    return LoopTarget(displacement=0.5 * (previous - length_x), phi=phi, pressure=p,
                      p_max=float(p_max), source=str(path),
                      pressure_definition=pressure_definition)


@dataclasses.dataclass
class CalibrationResult:
    """Outcome of a fit.

    Attributes:
      values: fitted parameters by name.
      loss: final loss.
      history: per evaluation ``(values, loss)``.
      evaluations: loop replays used (a gradient evaluation counts as one replay under
        ``jacfwd``, whose cost is measured in ``wall``).
      wall: seconds.
      method: ``"adam"`` or ``"nelder-mead"``.
    """

    values: dict
    loss: float
    history: list
    evaluations: int
    wall: float
    method: str


class LoopFit:
    """The loss of a candidate parameter set against a :class:`LoopTarget` (host object).

    Args:
      model, pair_fns, config: contact switches, pair-list factory, relaxation.
      system, state: the starting configuration (one member).
      target: the loop.
      names: contact parameters fitted (log space).
      tie_k_t: keep k_t' / k_n' fixed when k_n' is fitted and k_t' is not.
    """

    def __init__(self, model, pair_fns, config, system, state, target: LoopTarget,
                 names=("mu", "k_n"), *, tie_k_t: bool = True, affine: bool = True):
        self.model, self.pair_fns, self.config = model, pair_fns, config
        self.system, self.target, self.names = system, target, tuple(names)
        self.tie = tie_k_t and "k_n" in names and "k_t" not in names
        self.ratio = float(system.params.k_t) / float(system.params.k_n)
        self.affine = affine
        self.evaluations = 0
        # one plain replay first: the pair list gets the room the whole path needs
        self.state = with_room(model, pair_fns, config, system, state, target.displacement,
                               affine=affine)
        self._value = jit(self._pressure)

        def with_aux(theta):
            p, status = self._pressure(theta)
            return p, (p, status)

        self._jac = jit(jax.jacfwd(with_aux, has_aux=True))

    def params_of(self, theta) -> dict:
        values = {n: jnp.exp(t) for n, t in zip(self.names, theta)}
        if self.tie:
            values["k_t"] = self.ratio * values["k_n"]
        return values

    def _pressure(self, theta):
        params = replace(self.system.params, **self.params_of(theta))
        _, _, out = replay(self.model, self.pair_fns, self.config,
                           replace(self.system, params=params), self.state,
                           self.target.displacement, affine=self.affine,
                           pressure_definition=self.target.pressure_definition)
        return out.pressure, out.status

    def _check(self, status):
        codes = np.asarray(status)
        if np.any(codes == st.NON_FINITE):
            raise st.NonFiniteError("a candidate's replayed loop went non-finite: the fitted "
                                    "parameters left the stable range (lower the learning "
                                    "rate or bound them)")

    def loss(self, theta) -> float:
        p, status = self._value(jnp.asarray(theta))
        self._check(status)
        self.evaluations += 1
        r = (np.asarray(p) - self.target.pressure) / self.target.p_max
        return float(np.mean(r**2))

    def loss_and_grad(self, theta):
        jac, (p, status) = self._jac(jnp.asarray(theta))
        self._check(status)
        self.evaluations += 1
        r = (np.asarray(p) - self.target.pressure) / self.target.p_max
        j = np.asarray(jac) / self.target.p_max  # (S, names)
        return float(np.mean(r**2)), 2.0 * (j.T @ r) / r.size

    def values_of(self, theta) -> dict:
        return {n: float(v) for n, v in self.params_of(jnp.asarray(theta)).items()}


def calibrate(fit: LoopFit, initial: dict, *, steps: int = 30, learning_rate: float = 0.1,
              progress=None) -> CalibrationResult:
    """Fit ``fit.names`` from ``initial`` values with ``optax.adam`` in log space.

    The learning rate decays along a cosine to zero over ``steps`` (Adam's momentum would
    otherwise carry it past a minimum it cannot settle in); the best point seen is returned.
    """
    import optax

    theta = jnp.log(jnp.asarray([initial[n] for n in fit.names], float))
    opt = optax.adam(optax.cosine_decay_schedule(learning_rate, steps))
    opt_state = opt.init(theta)
    history, best = [], (np.inf, theta)
    t0 = time.perf_counter()
    for k in range(steps):
        loss, grad = fit.loss_and_grad(theta)
        history.append((fit.values_of(theta), loss))
        if loss < best[0]:
            best = (loss, theta)
        if progress is not None:
            progress(k, fit.values_of(theta), loss)
        updates, opt_state = opt.update(jnp.asarray(grad), opt_state, theta)
        theta = optax.apply_updates(theta, updates)
    return CalibrationResult(values=fit.values_of(best[1]), loss=float(best[0]),
                             history=history, evaluations=fit.evaluations,
                             wall=time.perf_counter() - t0, method="adam")


def nelder_mead(fit: LoopFit, initial: dict, *, budget: int = 30) -> CalibrationResult:
    """The derivative-free baseline: Nelder–Mead in log space, ``budget`` loss evaluations."""
    from scipy.optimize import minimize

    history = []
    t0 = time.perf_counter()

    def f(theta):
        loss = fit.loss(theta)
        history.append((fit.values_of(theta), loss))
        return loss

    x0 = np.log([initial[n] for n in fit.names])
    minimize(f, x0, method="Nelder-Mead",
             options=dict(maxfev=budget, initial_simplex=np.vstack(
                 [x0] + [x0 + 0.2 * np.eye(x0.size)[i] for i in range(x0.size)])))
    best = min(history, key=lambda h: h[1])
    return CalibrationResult(values=best[0], loss=float(best[1]), history=history,
                             evaluations=len(history), wall=time.perf_counter() - t0,
                             method="nelder-mead")
