"""`Copilot.act` never returns a non-finite action: strict alpha, cast-then-check inputs, checked outputs,
and bounded per-alpha caches (one TorchScript graph serves every alpha)."""

import numpy as np
import pytest
import torch

from csa_lightning.copilots import CSACopilot, NoCopilot, TeacherCopilot
from csa_lightning.copilots.base import LRUCache, all_finite, check_alpha
from csa_lightning.diffusion import edm
from csa_lightning.modules.forward_model import build_forward_predictor
from csa_lightning.modules.teacher import build_denoiser
from csa_lightning.nets import Normalizer

S, A = 8, 2


def denoiser(boundary_condition: bool):
    d = {"state_dim": S, "action_dim": A, "hidden_dim": 32, "num_layers": 2, "sigma_min": edm.SIGMA_MIN,
         "sigma_max": edm.SIGMA_MAX, "sigma_data": edm.SIGMA_DATA, "rho": edm.RHO}
    torch.manual_seed(0)
    net = build_denoiser(d, boundary_condition)
    for p in net.parameters():  # the zero-initialised output layer would make F = 0
        if p.ndim == 2 and p.abs().sum() == 0:
            torch.nn.init.normal_(p, std=0.1)
    return net


def csa(dagger: bool = False, scripted: bool = True) -> CSACopilot:
    forward = build_forward_predictor({"state_dim": S, "action_dim": A, "hidden_dim": 32, "num_layers": 2})
    return CSACopilot(denoiser(True), Normalizer(S, A), edm.SIGMA_MIN, edm.SIGMA_MAX, edm.RHO, forward, dagger, "cpu", scripted)


def teacher() -> TeacherCopilot:
    return TeacherCopilot(denoiser(False), Normalizer(S, A), edm.SIGMA_MIN, edm.SIGMA_MAX, edm.RHO, steps=6)


COPILOTS = {"csa-scripted": lambda: csa(), "csa-eager": lambda: csa(scripted=False), "csa-dagger": lambda: csa(True), "edm-teacher": teacher}


@pytest.mark.parametrize("bad", ["0.3", True, False, np.bool_(True), None, torch.tensor(0.3), [0.3]])
def test_alpha_must_be_a_real_number(bad):
    with pytest.raises(TypeError, match="alpha must be a real number"):
        check_alpha(bad)
    with pytest.raises(TypeError, match="alpha must be a real number"):
        NoCopilot(S, A).act(np.zeros(S, np.float32), np.zeros(A, np.float32), bad)


@pytest.mark.parametrize("bad", [float("nan"), -0.1, 1.0001, float("inf"), np.float64("nan")])
def test_alpha_must_be_in_unit_interval(bad):
    with pytest.raises(ValueError, match=r"alpha must be in \[0, 1\]"):
        check_alpha(bad)


@pytest.mark.parametrize("good", [0, 1, 0.5, np.float32(0.25), np.float64(0.75), np.int64(1)])
def test_real_alphas_are_accepted(good):
    assert check_alpha(good) == float(good) and type(check_alpha(good)) is float


@pytest.mark.parametrize("name", list(COPILOTS))
def test_finite_but_absurd_state_raises_instead_of_returning_nan(name):
    """float32 1e30 is finite, but overflows the network: the copilot names the input rather than return NaN."""
    copilot = COPILOTS[name]()
    s = np.zeros((3, S), np.float32)
    s[1] = 1e30
    a = np.zeros((3, A), np.float32)
    with pytest.raises(ValueError, match=r"non-finite action .* from finite inputs \(rows \[1\]; row 1: state \[1e\+30"):
        copilot.act(s, a, 0.5)
    with pytest.raises(ValueError, match=r"non-finite action"):
        copilot.act(torch.from_numpy(s), torch.from_numpy(a), 0.5)
    out = copilot.act(np.zeros((3, S), np.float32), a, 0.5)  # the same copilot still works on sane inputs
    assert np.isfinite(out).all()


@pytest.mark.parametrize("name", list(COPILOTS))
def test_values_beyond_float32_range_are_caught_on_the_cast(name):
    copilot = COPILOTS[name]()
    a = np.zeros(A, np.float32)
    s = np.zeros(S)
    s[3] = 1e39  # finite in float64, inf once cast to float32
    with pytest.raises(ValueError, match=r"state holds values beyond float32's range .*1e\+39"):
        copilot.act(s, a, 0.5)
    with pytest.raises(ValueError, match=r"state holds values beyond float32's range"):
        copilot.act(torch.from_numpy(s), torch.from_numpy(a), 0.5)
    with pytest.raises(ValueError, match=r"user_action holds values beyond float32's range"):
        copilot.act(np.zeros(S, np.float32), np.array([0.0, -1e39]), 0.5)


def test_nan_and_inf_inputs_name_the_input():
    copilot = csa()
    s = torch.zeros(2, S)
    s[0, 0] = float("inf")
    with pytest.raises(ValueError, match=r"state contains NaN or inf \(rows \[0\]\)"):
        copilot.act(s, torch.zeros(2, A), 0.5)
    with pytest.raises(ValueError, match=r"user_action contains NaN or inf \(rows \[1\]\)"):
        copilot.act(np.zeros((2, S), np.float32), np.array([[0, 0], [np.nan, 0]], np.float32), 0.5)


def test_float64_inputs_keep_their_dtype_and_agree_with_float32():
    copilot = csa()
    rng = np.random.default_rng(0)
    s, a = rng.normal(size=(4, S)), rng.uniform(-1, 1, size=(4, A))
    out64 = copilot.act(s, a, 0.3)
    assert out64.dtype == np.float64
    np.testing.assert_allclose(out64, copilot.act(s.astype(np.float32), a.astype(np.float32), 0.3), atol=1e-6)


def test_one_graph_serves_every_alpha_and_caches_stay_bounded(monkeypatch):
    copilot = csa()
    compiled = []
    original = CSACopilot._compile
    monkeypatch.setattr(CSACopilot, "_compile", lambda self, *args: compiled.append(1) or original(self, *args))
    s, a = np.zeros((1, S), np.float32), np.full((1, A), 0.3, np.float32)
    alphas = np.linspace(0.01, 0.99, 200).tolist()
    outs = [copilot.act(s, a, alpha) for alpha in alphas]
    assert len(compiled) == 1 and copilot._graph is not None
    assert len(copilot._sigmas) <= copilot._sigmas.maxsize
    eager = csa(scripted=False)  # the graph takes sigma as an input: it matches the eager path at every alpha
    for alpha, out in list(zip(alphas, outs))[::37]:
        np.testing.assert_allclose(out, eager.act(s, a, alpha), atol=1e-5)
    tc = teacher()
    for alpha in alphas:
        tc.sigmas(alpha)
    assert len(tc._sigmas) <= tc._sigmas.maxsize


def test_lru_cache_evicts_least_recently_used():
    cache = LRUCache(2)
    made = []
    make = lambda k: made.append(k) or k * 10  # noqa: E731
    assert cache.get(1, make) == 10 and cache.get(2, make) == 20 and cache.get(1, make) == 10
    cache.get(3, make)  # evicts 2, the least recently used
    assert len(cache) == 2 and made == [1, 2, 3]
    cache.get(1, make)
    cache.get(2, make)
    assert made == [1, 2, 3, 2]


def test_all_finite_handles_overflowing_sums():
    assert all_finite(torch.tensor([3e38, 3e38]))  # the sum overflows, the values do not
    assert not all_finite(torch.tensor([1.0, float("nan")]))
    assert not all_finite(torch.tensor([float("inf"), -float("inf")]))
