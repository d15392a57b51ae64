"""The fused C kernels against the torch operations they replace: the critic's per-head part,
the optimiser's Adam step with the soft update, and the bfloat16 path's passes."""

import math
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


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("form", ["preactivation", "additive"])
@pytest.mark.parametrize("K,H,A,B", [(1, 8, 1, 1), (5, 40, 2, 37), (3, 16, 8, 300)])
def test_td_step_in_one_pass_matches_the_torch_path(form, threads, K, H, A, B):
    """`Critic.td_step` (in the pre-activation form one kernel pass: forward, the loss gradient
    and the backward pass from the kept hidden layer; B = 300 spans two column chunks) against
    the torch path's forward, `td_loss_grad` and backward."""
    torch.set_num_threads(threads)
    g = torch.Generator().manual_seed(K * 10 + B)
    critic = Critic(6, A, K, H, form, generator=g)
    with torch.no_grad():
        critic.v.mul_(50)  # so that tanh saturates for some units
    obs = torch.randn(B, 6, generator=g)
    action = torch.rand(B, A, generator=g) * 2 - 1
    y = torch.randn(B, K, generator=g)
    outs = {}
    with torch.no_grad():
        for fused in (True, False):
            with kernels.use_kernels(fused):
                outs[fused] = critic.td_step(obs, action, y)
    torch.testing.assert_close(outs[True][0], outs[False][0], rtol=1e-5, atol=1e-5)
    assert outs[True][1].keys() == outs[False][1].keys()
    for name, want in outs[False][1].items():
        got = outs[True][1][name]
        assert got.shape == want.shape, name
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5 * want.abs().max().item(), msg=name)


def test_fast_tanh_is_tanh():
    """The kernel's tanh (a rational approximation) over the whole float range, via Q of one
    unit with v = 1, d = 0: Q = tanh(z)."""
    special = [0.0, 1e-8, -3e-4, 4e-4, 1e30, -1e30, math.inf, -math.inf, math.nan]
    z = torch.cat([torch.linspace(-12, 12, 200_001), torch.tensor(special)])
    one = torch.ones(1, 1)
    q = kernels.critic_forward(z.view(1, -1).contiguous(), torch.zeros(1, z.numel()),
                               torch.zeros(1, 1, 1), torch.zeros(1, 1), one, torch.zeros(1))
    # a few float ulps near +-1; a NaN stays a NaN (equal_nan), +-inf gives +-1
    torch.testing.assert_close(q.view(-1), torch.tanh(z), rtol=0, atol=5e-7, equal_nan=True)
    x = z.view(1, -1).to(torch.bfloat16)  # the actor's tanh, as layer 3 of one unit
    _, h3 = kernels.actor_out_forward(x, torch.zeros(1), torch.zeros(1, 1, 1), torch.zeros(1, 1))
    torch.testing.assert_close(h3, torch.tanh(x.float()), rtol=0, atol=5e-7, equal_nan=True)
    for threads in (1, 2):  # the elementwise pass of the shared layers, split over threads or not
        torch.set_num_threads(threads)
        torch.testing.assert_close(kernels.tanh(z), torch.tanh(z), rtol=0, atol=5e-7, equal_nan=True)
    y = z.clone()
    assert kernels.tanh(y, out=y) is y  # in place
    torch.testing.assert_close(y, torch.tanh(z), rtol=0, atol=5e-7, equal_nan=True)


@pytest.mark.parametrize("dtype, contiguous", [(torch.float32, True), (torch.float32, False), (torch.float64, True)])
def test_the_shared_layers_tanh_is_torch_s_in_value_and_gradient(dtype, contiguous):
    """networks.tanh: the kernel's on contiguous float32 CPU tensors, torch's otherwise; the same
    values (to a few float ulps) and the same gradient, 1 - tanh^2."""
    from iu.agent.networks import tanh

    x = torch.randn(7, 300, dtype=dtype, generator=torch.Generator().manual_seed(0)) * 3
    x = x if contiguous else x.t()
    x.requires_grad_(True)
    g = torch.randn(x.shape, dtype=dtype, generator=torch.Generator().manual_seed(1))
    y = tanh(x)
    (y * g).sum().backward()
    ref = x.detach().clone().requires_grad_(True)
    (torch.tanh(ref) * g).sum().backward()
    torch.testing.assert_close(y, torch.tanh(ref), rtol=0, atol=5e-7)
    torch.testing.assert_close(x.grad, ref.grad, rtol=0, atol=2e-6)
    assert (type(y.grad_fn).__name__ == "_TanhBackward") == (dtype == torch.float32 and contiguous)  # the kernel's


def test_the_in_place_tanh_stays_differentiable_where_autograd_records():
    """networks.tanh_ (the fast learner's no-grad passes) takes torch's tanh_ where autograd
    records its input, so that a backward pass through it is tanh's."""
    from iu.agent.networks import tanh_

    x = torch.randn(5, 40, generator=torch.Generator().manual_seed(0), requires_grad=True)
    y = tanh_(x * 2.0)
    y.sum().backward()
    torch.testing.assert_close(x.grad, 2.0 * (1 - torch.tanh(2.0 * x.detach()) ** 2))
    with torch.no_grad():
        z = x.detach() * 2.0
        version = z._version
        assert tanh_(z) is z and z._version > version  # in place, and known to be written
        torch.testing.assert_close(z, torch.tanh(2.0 * x.detach()), rtol=0, atol=5e-7)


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
    """No C compiler: one plain line on stderr, available() is False, and the critic still computes."""
    code = (
        "import torch\n"
        "from iu.agent import kernels\n"
        "from iu.agent.networks import Critic\n"
        "assert not kernels.available() and not kernels.available()\n"
        "print(Critic(4, 2, 3, 8)(torch.randn(5, 4), torch.rand(5, 2)).shape)\n"
        "from iu.agent.config import AgentConfig\n"
        "from iu.agent.learner import Learner\n"
        "from iu.agent.replay import Batch\n"
        "L = Learner(AgentConfig(actor_hidden=16, critic_hidden=16, precision='bfloat16'), 4, 2, 3)\n"
        "assert L._w3_shadow is None  # no kernels: the bf16 products convert W3 at each call\n"
        "b = Batch(torch.randn(8, 4), torch.rand(8, 2), torch.rand(8, 3), torch.randn(8, 4), torch.zeros(8))\n"
        "for _ in range(2): L.update(b)\n"
    )
    env = {"PATH": str(tmp_path), "CC": str(tmp_path / "no-such-cc"), "IU_KERNEL_CACHE": str(tmp_path),
           "HOME": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "torch.Size([5, 3])" in out.stdout
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("iu: the fused kernels are unavailable"), out.stderr


def test_kernel_build_is_cached(tmp_path, monkeypatch):
    """The shared object lands in the cache folder atomically and is reused."""
    code = "from iu.agent import kernels; assert kernels.available()"
    env = {**__import__("os").environ, "IU_KERNEL_CACHE": str(tmp_path)}
    for _ in range(2):
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
    built = sorted(p.name for p in tmp_path.iterdir())
    assert len(built) == 1 and built[0].startswith("iu_kernels-") and built[0].endswith(".so")


def test_kernel_builds_the_source_read_at_import(tmp_path):
    """A running process compiles the C source its wrappers were imported with, not whatever
    the file holds later (a source changed under a running sweep once gave its workers a kernel
    with another signature, and libgomp aborted them)."""
    code = (
        "from pathlib import Path\n"
        "from iu.agent import kernels\n"
        f"changed = Path({str(tmp_path / 'changed.c')!r})\n"
        "changed.write_text('this is not C')\n"
        "kernels.SOURCES = (changed, changed)  # the files on disk after an upgrade\n"
        "assert kernels.available()\n"
        "import torch; from iu.agent.networks import Critic\n"
        "print(Critic(4, 2, 3, 8)(torch.randn(5, 4), torch.rand(5, 2)).shape)\n"
    )
    env = {**__import__("os").environ, "IU_KERNEL_CACHE": str(tmp_path / "cache")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "torch.Size([5, 3])" in out.stdout
    assert [p.suffix for p in (tmp_path / "cache").iterdir()] == [".so"]  # no build leftovers


# ---------------------------------------------------------------- fused_passes.c


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("grad_dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("sizes", [(1,), (37, 70_001, 5)])  # 70_001: the threads' shares split tensors
def test_fused_adam_is_torch_adam_then_lerp(threads, grad_dtype, sizes):
    """Six steps of the kernel against torch's fused Adam (a bf16 gradient promoted for torch;
    weight decay on every other tensor) and `lerp_` of the targets: Adam equal within a float
    ulp or two, the target exactly `lerp_` of the kernel's own parameters, the shadows exactly
    bf16 of parameter and target."""
    torch.set_num_threads(threads)
    g = torch.Generator().manual_seed(sum(sizes))
    n = len(sizes)
    params = [torch.randn(size, generator=g) for size in sizes]
    targets = [torch.randn(size, generator=g) for size in sizes]
    refs = [p.clone() for p in params]
    wds = [1e-2 if j % 2 == 0 else 0.0 for j in range(n)]
    opt = torch.optim.Adam([{"params": [r], "weight_decay": wd} for r, wd in zip(refs, wds)], lr=3e-3,
                           betas=(0.8, 0.99), eps=1e-6, fused=True)
    ms, vs = [torch.zeros(size) for size in sizes], [torch.zeros(size) for size in sizes]
    lowp = grad_dtype == torch.bfloat16
    shadows = [torch.empty(size, dtype=torch.bfloat16) if lowp else None for size in sizes]
    t_shadows = [torch.empty(size, dtype=torch.bfloat16) if lowp else None for size in sizes]
    fused = kernels.FusedAdam(params, ms, vs, lrs=[3e-3] * n, weight_decays=wds, beta1=0.8, beta2=0.99,
                              eps=1e-6, shadows=shadows, targets=targets, tau=0.05, target_shadows=t_shadows)
    for step in range(1, 7):
        grads = [torch.randn(size, generator=g).to(grad_dtype) for size in sizes]
        for r, gr in zip(refs, grads):
            r.grad = gr.float()
        opt.step()
        targets_before, params_before = [t.clone() for t in targets], [p.clone() for p in params]
        fused.step(grads, float(step))
        for t, t0, p, p0 in zip(targets, targets_before, params, params_before):
            assert not torch.equal(p, p0)
            assert torch.equal(t, t0.lerp(p, 0.05))  # bitwise: the soft update of the new p
    for j in range(n):
        state = opt.state[refs[j]]
        torch.testing.assert_close(params[j], refs[j], rtol=0, atol=1e-6)
        torch.testing.assert_close(ms[j], state["exp_avg"], rtol=1e-6, atol=1e-7)
        torch.testing.assert_close(vs[j], state["exp_avg_sq"], rtol=1e-6, atol=1e-9)
        if lowp:
            assert torch.equal(shadows[j], params[j].to(torch.bfloat16))
            assert torch.equal(t_shadows[j], targets[j].to(torch.bfloat16))


def _actor_out_case(K, A, B, seed=0):
    """Layer-3 products, parameters and an actions' gradient at the actor's shapes (H = 200)."""
    g = torch.Generator().manual_seed(seed)
    H = 200
    x = torch.randn(K * H, B, generator=g) * 2
    b3, w4, b4 = torch.randn(K * H, generator=g), torch.randn(K, A, H, generator=g) * 0.1, torch.randn(K, A, generator=g)
    return x, b3, w4, b4, torch.randn(K, A, B, generator=g)


def _actor_out_torch(x, b3, w4, b4):
    """The torch expressions that `actor_out_forward` replaces."""
    K, A, H = w4.shape
    h3 = torch.tanh(x.float() + b3[:, None])
    act = torch.tanh(torch.baddbmm(b4.unsqueeze(2), w4, h3.view(K, H, -1)))
    return act, h3


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("K,A,B,threads", [(43, 2, 64, 2), (3, 1, 300, 1), (1, 5, 17, 2), (7, 2, 257, 2)])
def test_actor_out_forward_is_the_torch_expression(dtype, K, A, B, threads):
    x, b3, w4, b4, _ = _actor_out_case(K, A, B)
    x = x.to(dtype)
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        act, h3 = kernels.actor_out_forward(x, b3, w4, b4)
        act_only, none = kernels.actor_out_forward(x, b3, w4, b4, keep_h3=False)
    finally:
        torch.set_num_threads(previous)
    ref_act, ref_h3 = _actor_out_torch(x, b3, w4, b4)
    assert act.shape == (K, A, B) and h3.shape == (K * 200, B) and none is None
    torch.testing.assert_close(h3, ref_h3, rtol=0, atol=5e-7)
    torch.testing.assert_close(act, ref_act, rtol=1e-5, atol=2e-6)
    assert torch.equal(act_only, act)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("K,A,B,threads", [(43, 2, 64, 2), (3, 1, 300, 1), (1, 5, 17, 2), (7, 2, 257, 2)])
def test_actor_out_backward_is_the_torch_expression(dtype, K, A, B, threads):
    x, b3, w4, b4, g_act = _actor_out_case(K, A, B, seed=1)
    act, h3 = _actor_out_torch(x, b3, w4, b4)
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        g3, db3, dw4, db4 = kernels.actor_out_backward(g_act, act, h3, w4, dtype)
    finally:
        torch.set_num_threads(previous)
    g_out = torch.ops.aten.tanh_backward(g_act, act)
    ref_g3 = torch.ops.aten.tanh_backward(torch.bmm(w4.transpose(1, 2), g_out), h3.view(K, 200, B)).view(K * 200, B)
    assert g3.dtype == dtype and db3.dtype == dw4.dtype == db4.dtype == torch.float32
    if dtype == torch.bfloat16:  # bf16 rounding of the same values
        torch.testing.assert_close(g3.float(), ref_g3, rtol=2 ** -8, atol=1e-7)
        assert (g3 == ref_g3.to(torch.bfloat16)).float().mean() > 0.99
    else:
        torch.testing.assert_close(g3, ref_g3, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(db3, ref_g3.sum(1), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(dw4, torch.bmm(g_out, h3.view(K, 200, B).transpose(1, 2)), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(db4, g_out.sum(2), rtol=1e-5, atol=1e-5)


def test_fused_kernels_name_a_bad_argument():
    p, m, v = torch.zeros(4), torch.zeros(4), torch.zeros(4)
    adam = dict(lrs=[1e-3], weight_decays=[0.0], beta1=0.9, beta2=0.999, eps=1e-8)
    with pytest.raises(ValueError, match="exp_avg_sqs"):
        kernels.FusedAdam([p], [m], [torch.zeros(4, dtype=torch.float64)], **adam)
    with pytest.raises(ValueError, match="shadows"):
        kernels.FusedAdam([p], [m], [v], **adam, shadows=[torch.zeros(4)])  # not bf16
    with pytest.raises(ValueError, match="targets"):
        kernels.FusedAdam([p], [m], [v], **adam, targets=[torch.zeros(8)[::2]])  # not contiguous
    with pytest.raises(ValueError, match="tau"):
        kernels.FusedAdam([p], [m], [v], **adam, targets=[torch.zeros(4)], tau=0.7)
    with pytest.raises(ValueError, match="one of lrs per parameter"):
        kernels.FusedAdam([p], [m], [v], **{**adam, "lrs": []})
    fused = kernels.FusedAdam([p], [m], [v], **adam)
    with pytest.raises(ValueError, match="grads"):
        fused.step([torch.zeros(5)], 1.0)  # wrong size
    with pytest.raises(ValueError, match="grads"):
        fused.step([torch.zeros(4, dtype=torch.bfloat16)], 1.0)  # bf16 only with a shadow
    x, b3, w4, b4, g_act = _actor_out_case(2, 2, 8)
    with pytest.raises(ValueError, match="b3 must be"):
        kernels.actor_out_forward(x, b3[:-1], w4, b4)
    with pytest.raises(ValueError, match="x must be a 2-D float32 or bfloat16"):
        kernels.actor_out_forward(x.double(), b3, w4, b4)
    act, h3 = kernels.actor_out_forward(x, b3, w4, b4)
    with pytest.raises(ValueError, match="g_act must be"):
        kernels.actor_out_backward(g_act.transpose(1, 2), act, h3, w4)  # not contiguous
    with pytest.raises(ValueError, match="dtype must be"):
        kernels.actor_out_backward(g_act, act, h3, w4, torch.float16)
    with pytest.raises(ValueError, match="contiguous float32 CPU"):
        kernels.tanh(torch.zeros(4, 4).t())
    with pytest.raises(ValueError, match="contiguous float32 CPU"):
        kernels.tanh(torch.zeros(4, device="meta"))  # not memory the kernel can read
    with pytest.raises(ValueError, match="out must be"):
        kernels.tanh(torch.zeros(4), out=torch.zeros(5))
    buffer = torch.zeros(8)
    with pytest.raises(ValueError, match="x itself or memory apart"):
        kernels.tanh(buffer[:4], out=buffer[2:6])  # overlapping slices of one buffer
