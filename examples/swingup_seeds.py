"""Open-loop iLQG swing-up over several seeds: the table of docs/swingup.md.

    .venv/bin/python examples/swingup_seeds.py {quick|full} SEED [SEED ...]

For each seed: the study's standard training data, the alpha ARX model, f_SP (M = 10, structured
R, the study's fit settings), a plan on the model played open loop on the plant; prints one
markdown row per seed (success, final and best |theta - pi|, RMSE of the first 100 steps and of
the whole plan, energy at the end on the plant and in the plan). Figures go to /tmp/sw_MODESEED.
"""

import sys
from pathlib import Path

import torch

from dfsb.arx import ARXModel
from dfsb.experiments import StudySettings, fit_model
from dfsb.plant import standard_datasets
from dfsb.tasks.furuta import swingup_on_plant


def main(argv):
    if len(argv) < 2 or argv[0] not in ("quick", "full"):
        sys.exit(__doc__.strip().splitlines()[2].strip())
    torch.set_num_threads(1)
    quick = argv[0] == "quick"
    for seed in (int(s) for s in argv[1:]):
        settings = StudySettings.for_mode(quick)
        train = standard_datasets(seed, quick)["train"]
        arx = ARXModel.select([train], "alpha", "u")
        model = fit_model("sp", [train], train.dt, settings, seed, lags=10, r_kind="structured")
        model.attach_arx(arx)
        r = swingup_on_plant(model, arx, Path(f"/tmp/sw_{argv[0]}{seed}"), seed=seed, quick=quick,
                             quiet=True, gif=False)
        k, d = r["keys"], r["detail"]
        print(f"| {argv[0]} | {seed} | {'**yes**' if k['success'] else 'no'} | "
              f"{k['final_theta_error']:.3f} | {d['final_theta_dot']:.1f} | "
              f"{d['best_theta_error']:.3f}, {d['best_theta_dot']:.2f} | "
              f"{k['predicted_vs_plant_rmse']:.3f} | {d['predicted_vs_plant_rmse_whole_plan']:.3f} | "
              f"{d['energy_end_plant']:.2f} / {d['energy_end_predicted']:.2f} |", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
