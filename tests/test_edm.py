"""The EDM / consistency maths against the paper's formulas."""

import math

import pytest
import torch

from csa_lightning.diffusion import edm


def test_karras_grid_matches_paper_formula():
    T = 30
    grid = edm.karras_sigmas(T)
    for i in (0, 1, 9, 17, T - 1):
        expected = (80 ** (1 / 7) + i / (T - 1) * (0.002 ** (1 / 7) - 80 ** (1 / 7))) ** 7
        assert grid[i].item() == pytest.approx(expected, rel=1e-12)
    assert grid[0].item() == pytest.approx(80.0) and grid[-1].item() == pytest.approx(0.002)
    assert torch.all(grid[1:] < grid[:-1])


def test_karras_grid_rejects_single_level():
    with pytest.raises(ValueError, match="at least 2"):
        edm.karras_sigmas(1)


def test_edm_scalings_match_appendix():
    sigma = torch.tensor([0.002, 0.5, 3.0, 80.0], dtype=torch.float64)
    c_skip, c_out, c_in = edm.edm_scalings(sigma, 0.5)
    var = sigma**2 + 0.25
    torch.testing.assert_close(c_skip, 0.25 / var)
    torch.testing.assert_close(c_out, sigma * 0.5 / var.sqrt())
    torch.testing.assert_close(c_in, 1 / var.sqrt())
    # EDM's design: the effective training target of F has unit variance, c_skip^2 s^2 + (1 - c_skip)^2 sd^2 = c_out^2
    torch.testing.assert_close(c_skip**2 * sigma**2 + (1 - c_skip) ** 2 * 0.25, c_out**2)


def test_consistency_scalings_identity_at_sigma_min():
    sigma = torch.tensor([edm.SIGMA_MIN])
    c_skip, c_out, _ = edm.consistency_scalings(sigma)
    assert c_skip.item() == 1.0 and c_out.item() == 0.0
    # and they tend to EDM's far from the boundary
    big = torch.tensor([80.0], dtype=torch.float64)
    e_skip, e_out, _ = edm.edm_scalings(big)
    b_skip, b_out, _ = edm.consistency_scalings(big)
    assert b_skip.item() == pytest.approx(e_skip.item(), rel=1e-3)
    assert b_out.item() == pytest.approx(e_out.item(), rel=1e-3)


def test_student_is_exact_identity_at_sigma_min():
    from csa_lightning.nets import ConditionalDenoiserMLP, Preconditioned

    net = ConditionalDenoiserMLP(action_dim=3, state_dim=4, hidden_dim=32)
    for p in net.parameters():
        torch.nn.init.normal_(p)  # any weights: the boundary condition must not depend on them
    student = Preconditioned(net, boundary_condition=True, sigma_min=edm.SIGMA_MIN, sigma_data=0.5)
    x = torch.randn(16, 3)
    out = student(x, torch.full((16,), edm.SIGMA_MIN), torch.randn(16, 4), torch.randn(16, 4))
    assert torch.equal(out, x)


def test_heun_step_on_a_dirac_denoiser_lands_on_the_exact_ode_solution():
    y0 = torch.tensor([[0.3, -0.7]])
    denoiser = lambda x, s: y0.expand_as(x)  # noqa: E731  D(x; sigma) of a single data point
    x = torch.tensor([[2.0, 5.0]])
    sigma, sigma_next = torch.tensor([4.0]), torch.tensor([1.0])
    out = edm.heun_step(denoiser, x, sigma, sigma_next)
    # PF ODE dx/dsigma = (x - y0)/sigma  =>  x(sigma') = y0 + (x - y0) sigma'/sigma
    torch.testing.assert_close(out, y0 + (x - y0) * 1.0 / 4.0)
    # to sigma = 0 it is one Euler step and lands on the data point
    torch.testing.assert_close(edm.heun_step(denoiser, x, sigma, torch.tensor([0.0])), y0)


def test_heun_sampler_from_intermediate_sigma_and_nfe():
    y0 = torch.tensor([[1.0, 2.0]])
    calls = []

    def denoiser(x, s):
        calls.append(1)
        return y0.expand_as(x)

    sigmas = torch.cat([edm.karras_sigmas(6)[2:], torch.zeros(1)])  # start mid-grid
    out = edm.heun_sample(denoiser, torch.tensor([[9.0, -4.0]]), sigmas)
    torch.testing.assert_close(out, y0)
    assert len(calls) == edm.heun_nfe(len(sigmas)) == 2 * (len(sigmas) - 1) - 1


def test_alpha_to_sigma_endpoints_and_monotone():
    assert edm.alpha_to_sigma(0.0) == pytest.approx(edm.SIGMA_MIN)
    assert edm.alpha_to_sigma(1.0) == pytest.approx(edm.SIGMA_MAX)
    values = [edm.alpha_to_sigma(a / 10) for a in range(11)]
    assert all(b > a for a, b in zip(values, values[1:]))
    # the public code's level 9 of a 30-level grid counted from sigma_max
    assert edm.alpha_to_sigma(20 / 29) == pytest.approx(edm.karras_sigmas(30)[9].item(), rel=1e-9)
    for bad in (-0.1, 1.5, math.nan):
        with pytest.raises(ValueError):
            edm.alpha_to_sigma(bad)
