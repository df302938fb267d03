"""What every covariance function must be, checked in one place: k(X, X) symmetric and
positive semi-definite (to rounding), and its diagonal the ``diag`` the kernel reports."""

import torch


def assert_symmetric_psd(k, X: torch.Tensor) -> torch.Tensor:
    """Assert the kernel facts on windows X; returns K = k(X, X)."""
    K = k(X, X).detach()
    assert torch.allclose(K, K.T, rtol=1e-12, atol=1e-12 * K.abs().max())
    eig = torch.linalg.eigvalsh(K)
    assert eig.min() >= -1e-9 * eig.max()
    assert torch.allclose(k.diag(X).detach(), K.diagonal(), rtol=1e-10)
    return K
