"""Online GP updates (dfsb.online) against batch refits with the same hyperparameters."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from dfsb.errors import ModelError
from dfsb.online import ROWS, OnlineGP, cholupdate

NOISE = 0.05
TOL = 1e-8


class RBF:
    """k(a, b) = s2 exp(-|a - b|^2 / (2 l^2)), fixed hyperparameters."""

    def __init__(self, lengthscale=0.7, variance=1.3):
        self.lengthscale, self.variance = lengthscale, variance

    def __call__(self, A, B):
        return self.variance * torch.exp(-0.5 * torch.cdist(A, B) ** 2 / self.lengthscale ** 2)

    def diag(self, A):
        return torch.full((len(A),), self.variance, dtype=torch.float64)


def stream(n, dim=3, seed=0):
    rng = np.random.default_rng(seed)
    X = torch.from_numpy(rng.uniform(0.0, 3.0, (n, dim)))
    y = 2.0 + 3.0 * torch.sin(X).sum(1) + 0.1 * torch.from_numpy(rng.standard_normal(n))
    return X, y


def refit(X, y, Xs, kernel=RBF(), noise=NOISE, y_mean=0.0, y_scale=1.0):
    """Batch exact GP: Cholesky factor, mean and latent variance at Xs (target units)."""
    L = torch.linalg.cholesky(kernel(X, X) + noise * torch.eye(len(X), dtype=torch.float64))
    A = torch.linalg.solve_triangular(L, kernel(X, Xs), upper=False)
    beta = torch.linalg.solve_triangular(L, ((y - y_mean) / y_scale)[:, None], upper=False)[:, 0]
    var = kernel.diag(Xs) - (A * A).sum(0)
    return L, A.T @ beta * y_scale + y_mean, var * y_scale ** 2


def assert_matches_refit(gp, Xs, **kw):
    L, mean, var = refit(gp.X, gp.y, Xs, kernel=gp.kernel, noise=gp.noise_var,
                         y_mean=gp.y_mean, y_scale=gp.y_scale, **kw)
    m, v = gp.predict(Xs)
    assert (gp.L - L).abs().max() < TOL
    assert (m - mean).abs().max() < TOL
    assert (v - var).abs().max() < TOL


def test_cholupdate_equals_refactorisation():
    rng = np.random.default_rng(1)
    m = 2 * ROWS + 7                                       # several row chunks
    A = torch.from_numpy(rng.standard_normal((m, m)))
    K = A @ A.T / m + torch.eye(m, dtype=torch.float64)
    x = torch.from_numpy(rng.standard_normal(m))
    expected = torch.linalg.cholesky(K + torch.outer(x, x))
    assert (cholupdate(torch.linalg.cholesky(K), x) - expected).abs().max() < 1e-12


def test_adds_equal_batch_refit():
    X, y = stream(170)
    Xs, _ = stream(25, seed=9)
    gp = OnlineGP(RBF(), NOISE, X[:5], y[:5], y_mean=2.0, y_scale=3.0)
    for t in range(5, 120):
        gp.add(X[t], y[t])
    gp.add(X[120:170], y[120:170])                         # one block update
    assert len(gp) == 170 and torch.equal(gp.X, X)
    assert_matches_refit(gp, Xs)
    K = RBF()(X, X) + NOISE * torch.eye(170, dtype=torch.float64)
    assert (gp.alpha - torch.linalg.solve(K, (y - 2.0) / 3.0)).abs().max() < TOL


@pytest.mark.parametrize("i", [0, 41, 148, -1])
def test_remove_equals_refit_without_sample(i):
    X, y = stream(150)
    Xs, _ = stream(25, seed=9)
    gp = OnlineGP(RBF(), NOISE, X, y)
    gp.remove(i)
    keep = torch.arange(150) != range(150)[i]
    assert torch.equal(gp.X, X[keep]) and torch.allclose(gp.y, y[keep])
    assert_matches_refit(gp, Xs)


def test_remove_everything_then_add():
    X, y = stream(4)
    gp = OnlineGP(RBF(), NOISE, X[:3], y[:3])
    for _ in range(3):
        gp.remove(0)
    mean, var = gp.predict(X)
    assert len(gp) == 0 and torch.all(mean == 0.0) and torch.allclose(var, RBF().diag(X))
    gp.add(X[3], y[3])
    assert_matches_refit(gp, X)


@pytest.mark.parametrize("policy", ["window", "information"])
def test_budget_never_exceeded(policy):
    X, y = stream(400)
    Xs, _ = stream(20, seed=9)
    budget, t = 30, 10
    gp = OnlineGP(RBF(), NOISE, X[:t], y[:t], budget=budget, policy=policy)
    rng = np.random.default_rng(2)
    while t < len(X):
        k = int(rng.choice([1, 1, 1, 4, 45]))              # single samples and blocks
        gp.add(X[t:t + k], y[t:t + k])
        t += k
        assert len(gp) == min(budget, t)
    assert_matches_refit(gp, Xs)
    if policy == "information":                            # tracked diag(K^-1) has not drifted
        K = RBF()(gp.X, gp.X) + NOISE * torch.eye(budget, dtype=torch.float64)
        assert (gp._pinv - torch.linalg.inv(K).diagonal()).abs().max() < TOL


def test_window_keeps_latest_samples():
    X, y = stream(220)
    budget = 25
    gp = OnlineGP(RBF(), NOISE, X[:40], y[:40], budget=budget)
    assert torch.equal(gp.X, X[15:40])
    t = 40
    for k in [1, 3, 1, 30, 1, 7] * 4:
        gp.add(X[t:t + k], y[t:t + k])
        t += k
        assert torch.equal(gp.X, X[t - budget:t]) and torch.allclose(gp.y, y[t - budget:t])


def test_information_policy_drops_least_informative():
    X, y = stream(40)
    gp = OnlineGP(RBF(), NOISE, X[:20], y[:20])
    loss = gp.removal_loss()
    # Delta I_i = 1/2 (log det K - log det K_-i - log s2), by brute force
    K = RBF()(X[:20], X[:20]) + NOISE * torch.eye(20, dtype=torch.float64)
    brute = torch.stack([0.5 * (torch.logdet(K) - torch.logdet(K[keep][:, keep]) - np.log(NOISE))
                         for keep in (torch.arange(20) != i for i in range(20))])
    assert (loss - brute).abs().max() < 1e-10 and torch.all(loss >= 0)
    # a near-duplicate of sample 7 arrives: one of the pair is the least informative
    gp = OnlineGP(RBF(), NOISE, X[:20], y[:20], budget=20, policy="information")
    gp.add(X[7] + 1e-3, y[7])
    pair = torch.stack([X[7], X[7] + 1e-3])
    kept = torch.cdist(gp.X, pair).min(1).values == 0
    assert len(gp) == 20 and int(kept.sum()) == 1
    assert torch.equal(gp.X[~kept], torch.cat([X[:7], X[8:20]]))


@pytest.mark.parametrize("budget", [None, 15])
def test_prequential_equals_batch_on_seen_data(budget):
    X, y = stream(60)
    gp = OnlineGP(RBF(), NOISE, X[:3], y[:3], budget=budget, y_mean=2.0, y_scale=3.0)
    for t in range(3, 60):
        mean, var = gp.update(X[t], y[t])
        lo = 0 if budget is None else max(0, t - budget)
        _, m, v = refit(X[lo:t], y[lo:t], X[t:t + 1], y_mean=2.0, y_scale=3.0)
        assert (mean - m).abs().max() < TOL and (var - v).abs().max() < TOL


def test_matches_sklearn_posterior():
    sk = pytest.importorskip("sklearn.gaussian_process")
    kernels = pytest.importorskip("sklearn.gaussian_process.kernels")
    X, y = stream(80)
    Xs, _ = stream(30, seed=9)
    y_mean, y_scale = float(y.mean()), float(y.std())
    gp = OnlineGP(RBF(), NOISE, X[:10], y[:10], y_mean=y_mean, y_scale=y_scale)
    gp.add(X[10:50], y[10:50])
    for t in range(50, 80):
        gp.add(X[t], y[t])
    gp.remove(3)
    keep = torch.arange(80) != 3
    ref = sk.GaussianProcessRegressor(
        kernels.ConstantKernel(1.3) * kernels.RBF(0.7) + kernels.WhiteKernel(NOISE),
        optimizer=None).fit(X[keep].numpy(), ((y[keep] - y_mean) / y_scale).numpy())
    m_ref, s_ref = ref.predict(Xs.numpy(), return_std=True)
    mean, var = gp.predict(Xs)
    assert np.abs(mean.numpy() - (m_ref * y_scale + y_mean)).max() < TOL
    var_y = var + y_scale ** 2 * gp.noise_var                # sklearn's std includes the noise
    assert np.abs(var_y.numpy() - s_ref ** 2 * y_scale ** 2).max() < TOL


def test_periodic_retraining_rebuilds_factor():
    X, y = stream(50)
    calls = []

    def retrain(Xk, yk):
        calls.append(len(Xk))
        return RBF(lengthscale=0.5 + 0.1 * len(calls)), NOISE / 2

    gp = OnlineGP(RBF(), NOISE, X[:5], y[:5], budget=30, retrain=retrain, retrain_every=10)
    for t in range(5, 50):
        gp.add(X[t], y[t])
    assert calls == [15, 25, 30, 30]                      # after 10, 20, 30, 40 added samples
    assert gp.kernel.lengthscale == pytest.approx(0.9) and gp.noise_var == NOISE / 2
    assert_matches_refit(gp, X[:10])


def test_non_positive_pivot_rebuilds_with_jitter():
    X, y = stream(10)
    gp = OnlineGP(RBF(), 0.0, X, y)                        # no noise: a repeat is singular
    with pytest.warns(RuntimeWarning, match="jitter"):
        gp.add(X[4], y[4])
    assert gp.jitter > 0 and len(gp) == 11
    K = RBF()(gp.X, gp.X) + gp.jitter * torch.eye(11, dtype=torch.float64)
    assert (gp.L @ gp.L.T - K).abs().max() < 1e-10
    gp.add(X[0] + 0.3, y[0])                               # the jitter stays part of the noise
    assert (gp.L @ gp.L.T - RBF()(gp.X, gp.X) - gp.jitter * torch.eye(12)).abs().max() < 1e-10


def test_from_gp_and_kernel_without_diag():
    X, y = stream(30)
    y_mean, y_scale = y.mean(), y.std()
    trained = SimpleNamespace(kernel=RBF(), noise_var=torch.tensor(NOISE), X=X,
                              y=(y - y_mean) / y_scale, y_mean=y_mean, y_scale=y_scale)
    gp = OnlineGP.from_gp(trained, budget=40)
    assert torch.allclose(gp.y, y) and gp.budget == 40
    assert_matches_refit(gp, X[:5])
    plain = OnlineGP(lambda A, B: RBF()(A, B), NOISE, X, y, y_mean=float(y_mean),
                     y_scale=float(y_scale))
    for a, b in zip(plain.predict(X[:5]), gp.predict(X[:5])):
        assert (a - b).abs().max() < TOL


@pytest.mark.parametrize("kwargs", [{"policy": "fifo"}, {"budget": 0},
                                    {"retrain": lambda X, y: None}, {"retrain_every": 5}])
def test_invalid_options(kwargs):
    X, y = stream(5)
    with pytest.raises(ValueError):
        OnlineGP(RBF(), NOISE, X, y, **kwargs)


@pytest.mark.parametrize("policy,budget", [("window", None), ("window", 20), ("information", 20)])
def test_update_equals_predict_then_add(policy, budget):
    X, y = stream(70)
    a = OnlineGP(RBF(), NOISE, X[:10], y[:10], budget=budget, policy=policy, y_mean=2.0,
                 y_scale=3.0)
    b = OnlineGP(RBF(), NOISE, X[:10], y[:10], budget=budget, policy=policy, y_mean=2.0,
                 y_scale=3.0)
    t = 10
    for k in [1, 1, 3, 1, 25, 1, 1, 4, 1, 1, 1, 1] + [1] * 10:
        m_a, v_a = a.update(X[t:t + k], y[t:t + k])
        m_b, v_b = b.predict(X[t:t + k])
        b.add(X[t:t + k], y[t:t + k])
        assert (m_a - m_b).abs().max() < TOL and (v_a - v_b).abs().max() < TOL
        t += k
    assert torch.equal(a.X, b.X) and len(a) == (t if budget is None else budget)
    assert_matches_refit(a, X[:10])


def test_retrain_may_reset_the_standardisation():
    X, y = stream(40)
    gp = OnlineGP(RBF(), NOISE, X[:5], y[:5], y_mean=0.0, y_scale=1.0,
                  retrain=lambda Xk, yk: (RBF(), NOISE, float(yk.mean()), float(yk.std())),
                  retrain_every=10)
    for t in range(5, 40):
        gp.add(X[t], y[t])
    assert gp.retrains == 3 and torch.allclose(gp.y, y)
    assert gp.y_mean == pytest.approx(float(y[:35].mean()))       # set at the last retraining
    assert_matches_refit(gp, X[:10])
    bad = OnlineGP(RBF(), NOISE, X[:5], y[:5], retrain=lambda Xk, yk: (RBF(),),
                   retrain_every=1)
    with pytest.raises(ValueError, match="retrain must return"):
        bad.add(X[5], y[5])


# ----------------------------------------------------------------------------- sparse online form
def _sparse_gp(n=120, m=15, seed=0):
    from dfsb.kernels import RBF, Block, Poly
    from dfsb.sparse import SparseGP
    rng = np.random.default_rng(seed)
    X = torch.tensor(rng.normal(size=(n, 3)))
    y = torch.sin(X[:, 0]) + 0.5 * X[:, 2] + 0.05 * torch.tensor(rng.normal(size=n))
    x = Block("x", {"x": slice(0, 3)})
    gp = SparseGP(Poly(x) + RBF(x), m=m, center=False)
    gp.fit(X, y, max_iter=15)
    return gp, X, y


def test_sparse_online_window_equals_the_sparse_posterior_of_the_window():
    from dfsb.online import SparseOnlineGP
    from dfsb.sparse import SparseGP
    gp, X, y = _sparse_gp()
    rng = np.random.default_rng(1)
    Xn = torch.tensor(rng.normal(size=(30, 3)))
    yn = torch.sin(Xn[:, 0]) + 0.5 * Xn[:, 2]
    online = SparseOnlineGP(gp, budget=50, refresh=7)
    first, _ = online.update(Xn[:1], yn[:1])
    assert torch.allclose(first, SparseOnlineGP(gp, budget=50).predict(Xn[:1])[0], rtol=1e-12)
    for i in range(1, 30):
        online.update(Xn[i:i + 1], yn[i:i + 1])
    # the same hyperparameters, inducing windows and standardisation on the last 50 samples
    keep_X = torch.cat([X, Xn])[-50:]
    keep_y = torch.cat([y, yn])[-50:]
    ref = SparseGP(gp.kernel, m=gp.m, center=False)
    ref.log_noise.data.copy_(gp.log_noise.data)              # the kernel is shared
    ref.set_data(keep_X, keep_y)
    ref.set_inducing(gp.Z)
    ref.y_mean, ref.y_scale = gp.y_mean, gp.y_scale
    ref.y = (keep_y - gp.y_mean) / gp.y_scale
    ref._stats = None
    Xs = torch.tensor(rng.normal(size=(9, 3)))
    m1, v1 = online.predict(Xs)
    m2, v2 = ref.predict(Xs)
    assert torch.allclose(m1, m2, rtol=1e-7, atol=1e-8)
    assert torch.allclose(v1, v2, rtol=1e-8, atol=1e-10)


def test_sparse_online_refuses_what_it_cannot_do():
    from dfsb.online import SparseOnlineGP
    gp, _, _ = _sparse_gp(n=60, m=8)
    with pytest.raises(ModelError):
        SparseOnlineGP.from_gp(gp, budget=10, policy="information")
    with pytest.raises(ModelError):
        SparseOnlineGP.from_gp(gp, budget=10, retrain=lambda X, y: None, retrain_every=5)
