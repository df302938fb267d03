"""At each LQR catch of a ceiling run (``examples/learn_ceiling.py ceiling``: the loop's controller
on a fixed model pooled from RUNS, one episode per env seed): the basin check's models' predictions from
the switch state (the clamped LQR, 40 steps, on the linearisation, on the model it was
linearised from in full and on the planner's GP mean: ``MPCSettings.basin_model``) against the
plant's measured theta and the set-points sent; medians for the catches that held 300 LQR steps and for
the rest (docs/learn.md, "A box-respecting balance (session 7, cbal)").

    OMP_NUM_THREADS=1 PYTHONPATH=src python bench/catch_mismatch.py OUT.json SEEDS RUN [RUN ...] [-- --mpc KEY=VALUE ...]
"""
import sys, json
from pathlib import Path
import numpy as np
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
import learn_ceiling as LC
from dfsb.control import mpc as M
CTRLS = []
_init = M.MPCController.__init__
def init(self, *a, **k):
    _init(self, *a, **k); CTRLS.append(self); self._sw = []
M.MPCController.__init__ = init
_act = M.MPCController.act
def act(self, theta, alpha):
    before = self.mode
    k = len(self.sent)
    u = _act(self, theta, alpha)
    if before != "lqr" and self.mode == "lqr":
        x = self.dyn.state_from_history(self.theta, self.alpha, self.sent[:-1])
        self._sw.append((k, x.copy(), self.sent[-2] if len(self.sent) > 1 else 0.0, M.nearest_upright(self.theta[-1])))
    return u
M.MPCController.act = act
argv = sys.argv[1:]
extra = argv[argv.index("--") + 1:] if "--" in argv else []
argv = argv[:argv.index("--")] if "--" in argv else argv
out, seeds, runs = argv[0], argv[1], argv[2:]
LC.main(["ceiling", out, *runs, "--seeds", seeds, "--label", "catch mismatch", *extra])
rows = []
for c in CTRLS:
    b, lim = c._bal, c.lim
    if b is None: continue
    for (k, x, prev, tgt) in c._sw:
        z = np.asarray(x, float).copy(); z[b.dyn.slices["theta"]] += b.target - tgt
        act_th = [M.wrap_angle(t - tgt) for t in c.theta[k + 1:k + 41]]
        act_u = c.sent[k:k + 40]
        n = min(len(act_th), 40)
        if n < 10: continue
        act_th = np.array(act_th[:n])
        held = all(ph == "lqr" for ph in c.phases[k:k + 300]) and len(c.phases) >= k + 300
        row = {"k": k, "held300": held, "theta0": float((z - b.xs)[b.it]),
               "plant_umax": float(max(abs(v) for v in act_u[:n]))}
        # the basin check's models (MPCSettings.basin_model): the linearisation (""), the model
        # it was linearised from in full ("nl_": the SP's physics part), the planner's mean ("mean_")
        steps = {"": lambda d, u: b.c + b.A @ d + b.B * u,
                 "nl_": lambda d, u: b.dyn.step_numpy((b.xs + d)[None], np.array([[u]]))[0] - b.xs,
                 "mean_": lambda d, u: c.dyn.step_numpy((b.xs + d)[None], np.array([[u]]))[0] - b.xs}
        for tag, f in steps.items():
            d = z - b.xs; u = prev; pred, pu = [], []
            for j in range(n):
                u = lim.clamp(float(-(b.K @ d)[0]), u); d = f(d, u)
                pred.append(d[b.it]); pu.append(u)
            pred = np.array(pred)
            row.update({f"{tag}err10": float(abs(pred[9] - act_th[9])), f"{tag}err20": float(abs(pred[min(19, n-1)] - act_th[min(19, n-1)])),
                        f"{tag}err40": float(abs(pred[-1] - act_th[-1])), f"{tag}pred_umax": float(max(abs(v) for v in pu))})
        rows.append(row)
for r in rows: print(json.dumps(r))
for h in (True, False):
    rs = [r for r in rows if r["held300"] == h]
    if rs:
        for tag, name in (("", "linear"), ("nl_", "nonlinear (physics part)"), ("mean_", "planner's mean")):
            print("held" if h else "fell/short", len(rs), name, "median |pred-plant| theta at 10/20/40 steps: %.3f %.3f %.3f" % tuple(np.median([r[f"{tag}err{s}"] for r in rs]) for s in (10, 20, 40)),
                  "pred |u| max median %.2f, plant %.2f; plant at box %d" % (np.median([r[f"{tag}pred_umax"] for r in rs]), np.median([r["plant_umax"] for r in rs]), sum(r["plant_umax"] >= 1.2 - 1e-9 for r in rs)))
