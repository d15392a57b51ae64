"""The fused C kernel of the critic's per-head part against the torch path it replaces."""

import subprocess
import sys

import pytest
import torch

from iu.agent import kernels
from iu.agent.networks import Critic, _CriticHeads

pytestmark = [
    pytest.mark.usefixtures("one_thread"),
    pytest.mark.skipif(not kernels.available(), reason="no C compiler: the torch path is used"),
]


def _outputs(fused, z, action, params, additive, gq):
    """Q and the gradients wrt the trunk, the action (when per head) and the head parameters."""
    with kernels.use_kernels(fused):
        q = _CriticHeads.apply(z, action, *params, additive)
        inputs = [z, *params] + ([action] if action.requires_grad else [])
        return (q, *torch.autograd.grad(q, inputs, gq))


@pytest.mark.parametrize("form", ["preactivation", "additive"])
@pytest.mark.parametrize("per_head", [False, True])
@pytest.mark.parametrize("K,H,A,B", [(1, 8, 1, 1), (3, 48, 2, 7), (5, 40, 4, 64), (2, 16, 8, 300)])
def test_kernel_matches_torch_path(form, per_head, K, H, A, B):
    g = torch.Generator().manual_seed(K * 100 + B)
    critic = Critic(6, A, K, H, form, generator=g)
    # Larger head weights than at init, so that tanh saturates for some units.
    params = [p.detach().mul(50 if p is critic.v else 1).requires_grad_()
              for p in (critic.u, critic.c, critic.v, critic.d)]
    z = (2 * torch.randn(B, H, generator=g)).requires_grad_()
    shape = (B, K, A) if per_head else (B, A)
    action = (torch.rand(shape, generator=g) * 2 - 1).requires_grad_(per_head)
    gq = torch.randn(B, K, generator=g)
    got = _outputs(True, z, action, params, form == "additive", gq)
    want = _outputs(False, z, action, params, form == "additive", gq)
    for x, y in zip(got, want):
        assert x.shape == y.shape
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-5 * y.abs().max().item())


def test_kernel_matches_torch_path_on_two_threads():
    """The heads split over OpenMP threads, each with its own accumulator for dz."""
    torch.set_num_threads(2)
    g = torch.Generator().manual_seed(3)
    critic = Critic(6, 3, 9, 32, generator=g)
    params = [p.detach().requires_grad_() for p in (critic.u, critic.c, critic.v, critic.d)]
    z = torch.randn(16, 32, generator=g, requires_grad=True)
    action = (torch.rand(16, 9, 3, generator=g) * 2 - 1).requires_grad_()
    gq = torch.randn(16, 9, generator=g)
    for x, y in zip(_outputs(True, z, action, params, False, gq), _outputs(False, z, action, params, False, gq)):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("form", ["preactivation", "additive"])
@pytest.mark.parametrize("per_head", [False, True])
def test_value_and_action_grad_in_one_pass_matches_torch_path(form, per_head, threads):
    """The actor step's single kernel pass (Q and dQ/da together) against the torch path's
    forward and backward."""
    from iu.agent.networks import critic_heads_value_and_action_grad

    torch.set_num_threads(threads)
    K, H, A, B = 5, 40, 3, 37
    g = torch.Generator().manual_seed(11)
    critic = Critic(6, A, K, H, form, generator=g)
    params = (critic.u.detach(), critic.c.detach(), critic.v.detach().mul(50), critic.d.detach())
    z = 2 * torch.randn(B, H, generator=g)
    action = torch.rand((B, K, A) if per_head else (B, A), generator=g) * 2 - 1
    gq = torch.randn(B, K, generator=g)
    outs = {}
    for fused in (True, False):
        with kernels.use_kernels(fused):
            outs[fused] = critic_heads_value_and_action_grad(z, action, *params, form == "additive", gq)
    for x, y in zip(outs[True], outs[False]):
        assert x.shape == y.shape
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-5 * y.abs().max().item())


def test_fast_tanh_is_tanh():
    """The kernel's tanh (a rational approximation) over the whole float range, via Q of one
    unit with v = 1, d = 0: Q = tanh(z)."""
    z = torch.cat([torch.linspace(-12, 12, 200_001), torch.tensor([0.0, 1e-8, -3e-4, 4e-4, 1e30, -1e30])])
    one = torch.ones(1, 1)
    q = kernels.critic_forward(z.view(1, -1).contiguous(), torch.zeros(1, z.numel()),
                               torch.zeros(1, 1, 1), torch.zeros(1, 1), one, torch.zeros(1))
    torch.testing.assert_close(q.view(-1), torch.tanh(z), rtol=0, atol=5e-7)  # a few float ulps near +-1


def test_large_actions_and_other_dtypes_take_the_torch_path():
    assert not kernels.usable(torch.zeros(2), action_size=kernels.MAX_ACTION + 1)
    assert not kernels.usable(torch.zeros(2, dtype=torch.float64), action_size=2)
    assert kernels.usable(torch.zeros(2), action_size=2)
    with kernels.use_kernels(False):
        assert not kernels.usable(torch.zeros(2), action_size=2)
    critic = Critic(4, 9, 2, 8)  # action size 9: torch path, same shapes
    q = critic(torch.randn(3, 4), torch.rand(3, 9))
    assert q.shape == (3, 2)


def test_without_a_compiler_the_torch_path_is_used(tmp_path):
    """No C compiler: one warning, available() is False, and the critic still computes."""
    code = (
        "import warnings, torch\n"
        "from iu.agent import kernels\n"
        "from iu.agent.networks import Critic\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always')\n"
        "    assert not kernels.available()\n"
        "assert any('unavailable' in str(x.message) for x in w), w\n"
        "print(Critic(4, 2, 3, 8)(torch.randn(5, 4), torch.rand(5, 2)).shape)\n"
    )
    env = {"PATH": str(tmp_path), "CC": str(tmp_path / "no-such-cc"), "IU_KERNEL_CACHE": str(tmp_path),
           "HOME": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "torch.Size([5, 3])" in out.stdout


def test_kernel_build_is_cached(tmp_path, monkeypatch):
    """The shared object lands in the cache folder atomically and is reused."""
    code = "from iu.agent import kernels; assert kernels.available()"
    env = {**__import__("os").environ, "IU_KERNEL_CACHE": str(tmp_path)}
    for _ in range(2):
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
    built = sorted(p.name for p in tmp_path.iterdir())
    assert len(built) == 1 and built[0].startswith("critic_heads-") and built[0].endswith(".so")


def test_kernel_builds_the_source_read_at_import(tmp_path):
    """A running process compiles the C source its wrappers were imported with, not whatever
    the file holds later (a source changed under a running sweep once gave its workers a kernel
    with another signature, and libgomp aborted them)."""
    code = (
        "from pathlib import Path\n"
        "from iu.agent import kernels\n"
        f"changed = Path({str(tmp_path / 'changed.c')!r})\n"
        "changed.write_text('this is not C')\n"
        "kernels.SOURCE = changed  # the file on disk after an upgrade\n"
        "assert kernels.available()\n"
        "import torch; from iu.agent.networks import Critic\n"
        "print(Critic(4, 2, 3, 8)(torch.randn(5, 4), torch.rand(5, 2)).shape)\n"
    )
    env = {**__import__("os").environ, "IU_KERNEL_CACHE": str(tmp_path / "cache")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "torch.Size([5, 3])" in out.stdout
    assert [p.suffix for p in (tmp_path / "cache").iterdir()] == [".so"]  # no build leftovers
