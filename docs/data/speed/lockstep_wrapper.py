import sys, json, time
import jax; jax.config.update("jax_enable_x64", True)
import numpy as np
import jaxgran.protocol.cycle as C
calls = []
orig = C._step_with_room
def wrapped(*a, **k):
    out = orig(*a, **k)
    it = np.asarray(out[1].iterations); calls.append((int(it.max()), int(it.sum()), it.size))
    return out
C._step_with_room = wrapped
from jaxgran.config import Config
from jaxgran.runner import run
cfg = Config.from_toml(sys.argv[1])
t = time.time(); res = run(cfg, sys.argv[2], progress=False); wall = time.time() - t
mx = sum(c[0] for c in calls); sm = sum(c[1] for c in calls); b = calls[0][2]
print(json.dumps(dict(wall=wall, cycle_wall=res.header["cycle_wall_time_s"], step_calls=len(calls),
    lockstep_evals=mx * b, useful=sm, idle_fraction=1 - sm / (mx * b),
    it_mean=float(np.mean(res.rows["iterations"])), it_median=float(np.median(res.rows["iterations"])), it_max=int(np.max(res.rows["iterations"])),
    area=np.nanmean(res.table["area"], axis=0).tolist(), phi_max=np.nanmean(res.table["phi_max"], axis=0).tolist())))
