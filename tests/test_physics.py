"""Physical-model files: every valid file fits or says why in one line; sums of positions.

The property test writes TOML files over every combination of factor kinds (order 0-2, power,
each known transform, scale, coefficients, one variable or a sum, repeated variables in a
term, the constant term, several terms) and fits each with the physics kinds on tiny data.
"""

import itertools
import warnings
from collections import Counter

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from kernel_facts import assert_symmetric_psd
from dfsb.data import Trajectory, WindowSpec
from dfsb.errors import DfsbError, ModelError
from dfsb.gp import CompiledMean, ExactGP
from dfsb.kernels import TRANSFORMS, LinearCombination
from dfsb.model import DynamicsModel
from dfsb.physics import (Factor, PhiFeatures, PhysicalModel, build_kernel,
                          derivative_free_kernel, filtered_derivative_rows)

POSITIONS, INPUTS = ("q1", "q2"), ("u",)
DT = 0.01


def toy(n=90, seed=0):
    """Two positions, one input, an inverse-dynamics-like target with a cos(q1 + q2) part."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT
    q1 = 0.8 * np.sin(2.1 * t + 0.3) + 0.2 * np.sin(7.0 * t)
    q2 = 0.6 * np.sin(3.3 * t + 1.0) + 0.1 * t
    u = rng.normal(size=n)
    qdd1 = np.gradient(np.gradient(q1, DT), DT)
    f = 0.05 * qdd1 * np.cos(q2) + np.cos(q1 + q2) + 0.3 * u + 0.01 * rng.normal(size=n)
    return Trajectory(t=t, columns={"q1": q1, "q2": q2, "u": u, "f": f}, source="toy")


TRAJ = toy()


# ----------------------------------------------------------------------------- generated files
def _toml(value) -> str:
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return repr(value)


VARS = st.sampled_from(["q1", "q2", "u"])
SUMS = st.sampled_from([["q1", "q2"], ["q2", "q1"], ["q1", "u"]])


MISTAKES = {
    "unknown var": {"var": "q9"}, "order 3": {"order": 3}, "power 0": {"power": 0},
    "unknown fn": {"fn": "exp"}, "coef length": {"var": ["q1", "q2"], "coef": [1, 2, 3]},
    "zero coef": {"var": ["q1", "q2"], "coef": [1, 0]}, "real coef": {"var": "q1", "coef": [1.5]},
    "unknown key": {"colour": "red"}, "var twice": {"var": ["q1", "q1"]},
    "empty sum": {"var": []}, "scale text": {"fn": "sin", "scale": "big"},
    "scale without fn": {"scale": 2.0},
}


@st.composite
def factors(draw, valid=True):
    """One factor table: a variable or a sum, and any of order, power, fn, scale, coef."""
    table = {}
    if draw(st.booleans()):
        var = draw(SUMS)
        table["var"] = var
        if draw(st.booleans()):
            table["coef"] = draw(st.lists(st.sampled_from([-2, -1, 1, 2]), min_size=len(var),
                                          max_size=len(var)))
    else:
        table["var"] = draw(VARS)
    if draw(st.booleans()):
        table["order"] = draw(st.integers(0, 2))
    if draw(st.booleans()):
        table["power"] = draw(st.integers(1, 3))
    if draw(st.booleans()):
        table["fn"] = draw(st.sampled_from(sorted(TRANSFORMS)))
        if draw(st.booleans()):
            table["scale"] = draw(st.sampled_from([0.5, 2, -1.5]))
    if not valid:   # one mistake a user could make
        mistake = draw(st.sampled_from(sorted(MISTAKES)))
        if mistake == "scale without fn":
            table.pop("fn", None)
        table.update(MISTAKES[mistake])
    return table


@st.composite
def physics_files(draw):
    """(TOML text, whether the generator made it invalid on purpose)."""
    invalid = draw(st.integers(0, 9)) == 0          # one file in ten has a mistake
    terms = draw(st.lists(st.lists(factors(), min_size=0, max_size=3), min_size=1, max_size=4))
    if invalid:
        terms[draw(st.integers(0, len(terms) - 1))].append(draw(factors(valid=False)))
    lines = ['target = "f"']
    for term in terms:
        tables = ["{" + ", ".join(f"{k} = {_toml(v)}" for k, v in f.items()) + "}" for f in term]
        lines += ["[[term]]", "factors = [" + ", ".join(tables) + "]"]
    return "\n".join(lines) + "\n", invalid, terms


def _may_fail(terms) -> bool:
    """Files that are valid TOML physics but may not fit these windows: an input (no history)
    under a derivative or in a sum with a position (histories of different lengths)."""
    for f in itertools.chain.from_iterable(terms):
        names = f["var"] if isinstance(f["var"], list) else [f["var"]]
        if "u" in names and (len(names) > 1 or f.get("order", 0) > 0):
            return True
    return False


KINDS = ("pi", "sp", "pi-der")


def _fit_and_round_trip(text, kind, tmp):
    physics = PhysicalModel.from_toml(text, "generated.toml")
    spec = WindowSpec(task="inverse", target="f", positions=POSITIONS, inputs=INPUTS, lags=3)
    model = DynamicsModel.create(kind, spec, DT, physics=physics)
    with warnings.catch_warnings():   # e.g. the offset warning: one line in the CLI
        warnings.simplefilter("ignore")
        model.fit([TRAJ], max_points=40, max_iter=3)
    w = model.windows([TRAJ], max_points=None)
    mean, var = model.predict(w.X)
    assert torch.isfinite(mean).all() and torch.isfinite(var).all() and (var >= 0).all()
    path = tmp / f"{kind}.pt"
    model.save(path)
    back = DynamicsModel.load(path)
    mean2, var2 = back.predict(w.X)
    assert torch.allclose(mean2, mean, rtol=1e-9, atol=1e-12 * float(mean.abs().max() + 1))
    assert torch.allclose(var2, var, rtol=1e-7, atol=1e-12 * float(var.abs().max() + 1))


def test_every_generated_physics_file_fits_and_round_trips_or_says_why_in_one_line(tmp_path):
    counts = Counter()

    @settings(max_examples=45, deadline=None, derandomize=True, database=None)
    @given(physics_files())
    def check(file):
        text, invalid, terms = file
        counts["files"] += 1
        for kind in KINDS:
            try:
                _fit_and_round_trip(text, kind, tmp_path)
            except DfsbError as exc:
                message = str(exc)
                assert "\n" not in message and message, repr(message)
                assert invalid or _may_fail(terms), f"{kind} refused a valid file: {message}\n{text}"
                counts["refused"] += 1
            else:
                assert not invalid, f"{kind} accepted a file with a mistake:\n{text}"
                counts["fitted"] += 1

    check()
    print(f"\ngenerated physics files: {counts['files']}, fits (file x kind): "
          f"{counts['fitted']}, one-line refusals: {counts['refused']}")
    assert counts["files"] >= 40 and counts["fitted"] >= 60 and counts["refused"] >= 3


@pytest.mark.parametrize("mistake", sorted(MISTAKES))
def test_each_mistake_is_one_line_from_the_cli(tmp_path, capsys, mistake):
    from dfsb.cli import main
    from dfsb.data import save_trajectory
    data = tmp_path / "toy.csv"
    save_trajectory(TRAJ, data)
    table = {"var": "q1", "order": 1}
    if mistake == "scale without fn":
        table.pop("fn", None)
    table.update(MISTAKES[mistake])
    factor = "{" + ", ".join(f"{k} = {_toml(v)}" for k, v in table.items()) + "}"
    phys = tmp_path / "bad.toml"
    phys.write_text(f'target = "f"\n[[term]]\nfactors = [{factor}]\n')
    code = main(["fit", "--data", str(data), "--task", "inverse", "--target", "f",
                 "--positions", "q1,q2", "--input", "u", "--model", "pi", "--physics", str(phys),
                 "--lags", "3", "--max-iter", "2", "--quiet", "--out", str(tmp_path / "m.pt")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.startswith("dfsb: error: ") and "\n" not in err, err
    assert str(phys) in err
    assert not (tmp_path / "m.pt").exists()


ISSUE_FILE = """target = "tau2"
[[term]]
factors = [{var = "q3", order = 2}, {var = "q3", fn = "cos"}]
"""


def test_the_issue_file_fits_and_its_model_loads(tmp_path, capsys):
    """The three lines of issue 11 crashed `dfsb fit` (a sort of tuples mixing None and str)."""
    from dfsb.cli import main
    from dfsb.data import save_trajectory
    rng = np.random.default_rng(3)
    t = np.arange(120) * DT
    q3 = np.sin(2.0 * t)
    cols = {"q2": np.cos(1.3 * t), "q3": q3,
            "tau2": -4.0 * q3 * np.cos(q3) + 0.01 * rng.normal(size=t.size)}
    data, phys, out = tmp_path / "arm.csv", tmp_path / "arm.toml", tmp_path / "arm.pt"
    save_trajectory(Trajectory(t=t, columns=cols, source="arm"), data)
    phys.write_text(ISSUE_FILE)
    args = ["--data", str(data)]
    assert main(["fit", *args, "--task", "inverse", "--target", "tau2", "--positions", "q2,q3",
                 "--model", "pi", "--physics", str(phys), "--lags", "4", "--max-iter", "20",
                 "--quiet", "--out", str(out)]) == 0
    assert main(["evaluate", "--model", str(out), *args, "--json"]) == 0
    import json
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["nrmse"] < 0.2


def _saved_model(tmp_path):
    physics = PhysicalModel.from_toml(ISSUE_FILE.replace("tau2", "f").replace("q3", "q1") + "[[term]]\nfactors = []\n")
    spec = WindowSpec(task="inverse", target="f", positions=POSITIONS, inputs=INPUTS, lags=3)
    model = DynamicsModel.create("pi", spec, DT, physics=physics)
    model.fit([TRAJ], max_points=40, max_iter=3)
    path = tmp_path / "m.pt"
    model.save(path)
    return path, torch.load(path, weights_only=True)


def test_a_model_file_that_reads_but_cannot_be_rebuilt_says_what_is_wrong(tmp_path):
    import json
    path, payload = _saved_model(tmp_path)
    desc = json.loads(payload["description"])
    desc["physics_text"] = desc["physics_text"].replace('fn = "cos"', 'fn = "erf"')
    torch.save({**payload, "description": json.dumps(desc)}, path)
    with pytest.raises(ModelError, match=r"cannot rebuild the pi model .*unknown fn 'erf'") as e:
        DynamicsModel.load(path)
    assert "damaged" not in str(e.value) and "\n" not in str(e.value)
    # hyperparameters of another kernel (e.g. a file from a dfsb whose kernels differ)
    path, payload = _saved_model(tmp_path)
    state = dict(payload["state"])
    key = next(k for k in state if k.endswith("log_sigma"))
    state[key] = torch.zeros(state[key].numel() + 2, dtype=torch.float64)
    torch.save({**payload, "state": state}, path)
    with pytest.raises(ModelError, match=r"stored hyperparameters do not fit the pi kernel.*refit"):
        DynamicsModel.load(path)
    # a description that is not JSON is a damaged file
    torch.save({**payload, "description": "{not json"}, path)
    with pytest.raises(ModelError, match=r"description or training data cannot be read"):
        DynamicsModel.load(path)


# ----------------------------------------------------------------------------- sums of positions
M = 4
LAYOUT = {"q1": slice(0, M + 1), "q2": slice(M + 1, 2 * M + 2), "u": slice(2 * M + 2, 2 * M + 3)}


def windows(n, seed=0):
    return torch.randn(n, 2 * M + 3, generator=torch.Generator().manual_seed(seed),
                       dtype=torch.float64)


def randomise(kernel, seed=1):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in kernel.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g, dtype=torch.float64))
    return kernel


def physics(*factor_tables) -> PhysicalModel:
    text = 'target = "f"\n' + "".join(f"[[term]]\nfactors = [{f}]\n" for f in factor_tables)
    return PhysicalModel.from_toml(text)


def test_sum_factors_parse_and_describe():
    pm = physics('{var = ["q2", "q3"], fn = "cos"}', '{var = ["q1", "q2"], coef = [1, -1], order = 1}',
                 '{var = ["q1", "q2"], coef = [2, -3], fn = "sin", scale = 2, power = 2}',
                 '{var = "q1", order = 2}, {var = "q1", fn = "cos"}')
    assert [t.describe() for t in pm.terms] == [
        "cos(q2 + q3)", "(q1 - q2)'", "sin(2*(2*q1 - 3*q2))^2", "q1'' * cos(q1)"]
    assert pm.terms[1].factors[0] == Factor(("q1", "q2"), order=1, coef=(1, -1))
    assert Factor("q1") == Factor(("q1",), coef=(1,)) and not Factor("q1").is_sum
    assert pm.variables() == {"q1", "q2", "q3"}
    with pytest.raises(ModelError, match=r"unknown variables \['q3', 'q7'\] \(term 1: cos"):
        physics('{var = ["q2", "q3"], fn = "cos"}', '{var = "q7"}').check_variables(LAYOUT)


def test_cos_of_a_sum_equals_the_explicit_features():
    """k(a, b) = sum_j s_j cos(q1_j + q2_j)(a) cos(q1_j + q2_j)(b) on a two-position window."""
    k = randomise(derivative_free_kernel(physics('{var = ["q1", "q2"], fn = "cos"}'), LAYOUT, DT))
    X = windows(25)
    s = k.log_sigma.exp().detach()
    # a transformed position reads its newest sample (docs/decisions.md, physics that extrapolates)
    phi = torch.cos(X[:, LAYOUT["q1"]] + X[:, LAYOUT["q2"]])[:, :1]
    assert torch.allclose(k(X, X).detach(), (phi * s) @ phi.T, rtol=1e-12, atol=1e-12)
    # signed, with a transform of the difference history: sin(2 (q1 - 2 q2)'), order 1
    k = randomise(derivative_free_kernel(
        physics('{var = ["q1", "q2"], coef = [1, -2], order = 1, fn = "sin", scale = 2}'), LAYOUT, DT))
    h = X[:, LAYOUT["q1"]] - 2 * X[:, LAYOUT["q2"]]
    phi = torch.sin(2 * (h[:, :-1] - h[:, 1:]) / DT)
    s = k.log_sigma.exp().detach()
    assert torch.allclose(k(X, X).detach(), (phi * s) @ phi.T, rtol=1e-12, atol=1e-12)
    # a plain sum of degree 2 reads the increments of the sum's history, as one position would
    k = randomise(derivative_free_kernel(physics('{var = ["q1", "q2"], power = 2}'), LAYOUT, DT))
    X2 = X.clone()
    X2[:, LAYOUT["q1"]] += X2[:, LAYOUT["q2"]]
    one = randomise(derivative_free_kernel(physics('{var = "q1", power = 2}'), LAYOUT, DT))
    assert torch.allclose(k(X, X).detach(), one(X2, X2).detach(), rtol=1e-12)


def test_phi_of_a_sum_is_the_sum_of_the_filtered_derivatives():
    pole, lags = 0.5, M
    pm = physics('{var = ["q1", "q2"], coef = [1, -1], order = 1}',
                 '{var = ["q1", "q2"], order = 2}, {var = ["q1", "q2"], fn = "cos"}',
                 '{var = ["q1", "u"], coef = [2, 1]}')
    phi = PhiFeatures(pm, LAYOUT, DT, lags, pole)
    X = windows(10)
    D = filtered_derivative_rows(lags, DT, pole, pole)
    d1, d2 = X[:, LAYOUT["q1"]] @ D.T, X[:, LAYOUT["q2"]] @ D.T
    by_hand = torch.stack([d1[:, 1] - d2[:, 1],
                           (d1[:, 2] + d2[:, 2]) * torch.cos(d1[:, 0] + d2[:, 0]),
                           2 * d1[:, 0] + X[:, -1]], 1)
    assert torch.allclose(phi(X), by_hand, rtol=1e-12, atol=1e-9)



def test_phi_from_given_derivatives_such_as_a_simulators_true_state():
    """PhysicalModel.phi on [q, qd, qdd] handed in (bench/noise_floor.py's physics limit)."""
    pm = physics('{var = "q1", order = 2}, {var = ["q1", "q2"], fn = "cos"}',
                 '{var = "q2", order = 1, power = 2}, {var = "q1", fn = "sin", scale = 2}', '')
    rng = np.random.default_rng(0)
    d = {v: torch.as_tensor(rng.normal(size=(7, 3))) for v in ("q1", "q2")}
    by_hand = torch.stack([d["q1"][:, 2] * torch.cos(d["q1"][:, 0] + d["q2"][:, 0]),
                           d["q2"][:, 1] ** 2 * torch.sin(2 * d["q1"][:, 0]), torch.ones(7)], 1)
    assert torch.allclose(pm.phi(d, 7), by_hand, rtol=1e-12)
    assert torch.equal(physics('').phi({}, 4), torch.ones(4, 1, dtype=torch.float64))   # constant only


SUM_MODEL = ['{var = ["q1", "q2"], fn = "cos"}', '{var = ["q1", "q2"], coef = [1, -1], order = 2}',
             '{var = "q1", order = 1, power = 2}, {var = ["q2", "q1"], fn = "sin", scale = 2}', '']


@pytest.mark.parametrize("kind", ["pi", "sp", "pi-der", "sp-der"])
def test_sum_kernels_are_symmetric_psd(kind):
    k = build_kernel(kind, LAYOUT, ["q1", "q2"], ["u"], DT, physics=physics(*SUM_MODEL), lags=M,
                     der_pole=0.1)
    X = windows(60)
    k.init_from_data(X)
    randomise(k)
    assert_symmetric_psd(k, X)


def test_compiled_mean_keeps_its_fast_path_on_sums():
    """LinearCombination is linear to CompiledMean: no generic (slow) term, the same mean."""
    k = build_kernel("sp", LAYOUT, ["q1", "q2"], ["u"], DT, physics=physics(*SUM_MODEL), lags=M)
    X = windows(80)
    gp = ExactGP(k)
    gp.set_data(X, torch.cos(X[:, 0] + X[:, M + 1]) + 0.1 * X[:, -1])
    k.init_from_data(gp.X)
    randomise(k)
    assert any(isinstance(m, LinearCombination) for m in k.modules())
    cm = CompiledMean(gp)
    assert cm.generic == 0
    W = windows(30, seed=5)
    with torch.no_grad():
        ref = gp.mean_function()(W)
    assert torch.allclose(cm(W), ref, atol=1e-10, rtol=0)
    assert np.allclose(cm.numpy(W.numpy()), ref.numpy(), atol=1e-10, rtol=0)


def test_sum_of_an_input_and_a_position_needs_equal_histories():
    with pytest.raises(ModelError, match=r"term 1 \(cos\(q1 \+ u\)\): a sum of variables needs "
                                         r"histories of one length \(q1 has 5, u has 1"):
        derivative_free_kernel(physics('{var = ["q1", "u"], fn = "cos"}'), LAYOUT, DT)


def _n_terms(kernel):
    from dfsb.kernels import Sum
    return len(kernel.parts) if isinstance(kernel, Sum) else 1


def test_duplicate_terms_are_merged_only_when_they_build_the_same_kernel():
    lay = {"q1": slice(0, 3), "q2": slice(3, 6)}                     # two lags: few values
    same = physics('{var = "q1", order = 2}, {var = "q1", fn = "cos"}',
                   '{var = "q1", fn = "cos"}, {var = "q1", order = 2}',   # reordered
                   '', '')
    assert _n_terms(derivative_free_kernel(same, lay, DT)) == 2
    # first and second differences are different kernels (docs/decisions.md): both kept
    orders = physics('{var = "q1", order = 1}, {var = "q1", fn = "cos"}',
                     '{var = "q1", order = 2}, {var = "q1", fn = "cos"}')
    assert _n_terms(derivative_free_kernel(orders, lay, DT)) == 2
    different = physics('{var = "q1", order = 1, fn = "sign"}', '{var = "q2", order = 1, fn = "sign"}',
                        '{var = ["q1", "q2"], order = 1, fn = "sign"}', '{var = "q1", fn = "cos"}',
                        '{var = "q1", fn = "cos", scale = 2}', '{var = "q1", power = 2}')
    assert _n_terms(derivative_free_kernel(different, lay, DT)) == 6


def test_a_sum_factor_from_the_cli_captures_cos_of_a_sum(tmp_path, capsys):
    """tau = 2 cos(q1 + q2) + 0.5 u: the file with the sum factor fits it; without it, it cannot."""
    import json
    from dfsb.cli import main
    from dfsb.data import save_trajectory
    rng = np.random.default_rng(4)
    t = np.arange(400) * DT
    q1, q2 = 1.2 * np.sin(1.7 * t + 0.4), 1.1 * np.sin(2.9 * t + 2.0)
    u = rng.normal(size=t.size)
    tau = 2 * np.cos(q1 + q2) + 0.5 * u + 0.01 * rng.normal(size=t.size)
    cols = {"q1": q1, "q2": q2, "u": u, "tau": tau}
    data = tmp_path / "two.csv"
    save_trajectory(Trajectory(t=t, columns=cols, source="two"), data)
    scores = {}
    for name, extra in (("sum", '[[term]]\nfactors = [{var = ["q1", "q2"], fn = "cos"}]\n'),
                        ("without", "")):
        phys, out = tmp_path / f"{name}.toml", tmp_path / f"{name}.pt"
        phys.write_text('target = "tau"\n[[term]]\nfactors = [{var = "u"}]\n[[term]]\n'
                        'factors = [{var = "q1", fn = "cos"}]\n' + extra)
        assert main(["fit", "--data", str(data), "--task", "inverse", "--target", "tau",
                     "--positions", "q1,q2", "--input", "u", "--model", "pi", "--physics",
                     str(phys), "--lags", "3", "--max-points", "150", "--max-iter", "60",
                     "--quiet", "--out", str(out)]) == 0
        capsys.readouterr()
        assert main(["evaluate", "--model", str(out), "--data", str(data), "--json"]) == 0
        scores[name] = json.loads(capsys.readouterr().out)["nrmse"]
    assert scores["sum"] < 0.05 < 0.3 < scores["without"], scores
