"""The fused CPU kernels, compiled on first use: the critic's per-head part (`critic_heads.c`)
and the fused elementwise passes (`fused_passes.c`: the optimiser step with the soft update, and
the actor's per-head layers 3-4 after their layer-3 product, forward and backward; see its
header).

Why the critic kernel: at K = 43 the critic's per-head tensors (K, 400, B) do not fit in the L2
cache, and the plain torch path makes about ten passes over them per update (the addmm of the
action, the trunk add, tanh, the product with v, and as many again backwards). The C kernel
keeps each head's hidden row in registers and L1; the backward pass recomputes it. See
docs/performance.md for what it bought.

The sources are compiled together with the system C compiler (`$CC`, else `cc`) into a cache
folder (`$IU_KERNEL_CACHE`, else `~/.cache/iu/kernels`), keyed by the sources, the flags and the CPU,
and loaded with ctypes; it splits the heads over torch's OpenMP threads. Where
there is no compiler, the build fails, or `IU_KERNELS=0` is set, `available()` is False and the
networks use the plain torch path, which computes the same function.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import torch

# Compiled as one translation unit, in this order (fused_passes.c uses critic_heads.c's tanh).
SOURCES = (Path(__file__).with_name("critic_heads.c"), Path(__file__).with_name("fused_passes.c"))
# Read once, at import: a process compiles the sources its own wrappers below were written for,
# even if the files on disk change while it runs (an upgrade under a running sweep once loaded a
# kernel with two more arguments than these wrappers pass; libgomp then aborted the workers).
_SOURCE_TEXTS = tuple(path.read_bytes() for path in SOURCES)
# No -ffast-math: linked into a shared object it sets flush-to-zero for the whole process.
# These flags let the compiler vectorise the reductions and fuse a * b + c into one FMA (which
# -std=c99 alone forbids): the critic kernel's rational tanh is a chain of them, and with FMAs
# its passes ran 1.3-1.4x faster (K = 43, B = 64, one thread: forward 568 -> 403 us, backward
# 1017 -> 774, the actor step's pass 888 -> 645).
FLAGS = ["-O3", "-march=native", "-mprefer-vector-width=512", "-fopenmp", "-fPIC", "-shared",
         "-fno-math-errno", "-fno-trapping-math", "-fno-signed-zeros", "-fassociative-math",
         "-ffp-contract=fast", "-std=c99"]

MAX_ACTION = 8
"""The largest action size the kernel handles (larger ones take the torch path)."""

_lock = threading.Lock()
_lib: ctypes.CDLL | None = None
_tried = False
_enabled = True
_P = ctypes.c_void_p
_I = ctypes.c_int


def _cpu_key() -> str:
    try:  # a cluster's nodes can share a home folder but not an instruction set
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return line
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _build() -> ctypes.CDLL:
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not compiler:
        raise RuntimeError("no C compiler (cc or gcc) on PATH")
    key = hashlib.sha256(b"\0".join([*_SOURCE_TEXTS, " ".join(FLAGS).encode(), compiler.encode(),
                                     _cpu_key().encode()])).hexdigest()[:16]
    cache = Path(os.environ.get("IU_KERNEL_CACHE") or Path.home() / ".cache" / "iu" / "kernels")
    target = cache / f"iu_kernels-{key}.so"
    if not target.is_file():
        cache.mkdir(parents=True, exist_ok=True)
        # Build beside the target and rename: concurrent workers never load a half-written file.
        fd, tmp = tempfile.mkstemp(dir=cache, suffix=".so.tmp")
        os.close(fd)
        src = Path(tmp).with_suffix(".c")
        try:
            src.write_bytes(b"\n".join(_SOURCE_TEXTS))
            proc = subprocess.run([compiler, *FLAGS, "-o", tmp, str(src), "-lm"],
                                  capture_output=True, text=True, timeout=120)
            if proc.returncode != 0:
                raise RuntimeError(f"{compiler} failed: {proc.stderr.strip()[:500]}")
            os.replace(tmp, target)
        finally:
            for leftover in (tmp, src):
                if os.path.exists(leftover):
                    os.unlink(leftover)
    lib = ctypes.CDLL(str(target))
    lib.critic_heads_forward.argtypes = [_I, _I, _I, _I, _P, _P, _I, _P, _P, _P, _P, _P, _I]
    lib.critic_heads_forward.restype = _I
    lib.critic_heads_backward.argtypes = [_I, _I, _I, _I, _P, _P, _I, _P, _P, _P, _P, _P, _P,
                                          _P, _P, _P, _P, _P, _I]
    lib.critic_heads_backward.restype = _I
    lib.critic_heads_td_step.argtypes = [_I, _I, _I, _I, _P, _P, _P, _P, _P, _P, _P, ctypes.c_float, _P, _P,
                                         _P, _P, _P, _P, _P, _I]
    lib.critic_heads_td_step.restype = _I
    lib.critic_chunk.argtypes = []
    lib.critic_chunk.restype = _I
    _D, _L = ctypes.c_double, ctypes.c_long
    lib.adam_soft_update.argtypes = [_I, _P, _P, _P, _P, _P, _P, _D, _P, _P, _D, _D, _D, _P, _P, _D, _P, _I]
    lib.adam_soft_update.restype = None
    lib.actor_out_forward.argtypes = [_L, _L, _L, _L, _P, _P, _P, _P, _P, _P, _P, _I]
    lib.actor_out_forward.restype = None
    lib.actor_out_backward.argtypes = [_L, _L, _L, _L, _P, _P, _P, _P, _P, _P, _P, _P, _P, _P, _I]
    lib.actor_out_backward.restype = None
    lib.tanh_forward.argtypes = [_L, _P, _P, _I]
    lib.tanh_forward.restype = None
    return lib


def available() -> bool:
    """True when the kernel is built and loaded (built on the first call)."""
    global _lib, _tried
    if _tried:
        return _lib is not None
    with _lock:
        if not _tried:
            if os.environ.get("IU_KERNELS", "1") != "0":
                try:
                    _lib = _build()
                except (OSError, RuntimeError, subprocess.SubprocessError) as e:
                    # One plain line on stderr (a warnings.warn would print a stray source line).
                    print(f"iu: the fused kernels are unavailable ({e}); using the plain torch path "
                          f"(the same function, slower)", file=sys.stderr)
            _tried = True
    return _lib is not None


def usable(*tensors: torch.Tensor, action_size: int = 0) -> bool:
    """Whether the kernels compute on these tensors: float32 on the CPU, an action size (for the
    critic kernel) of at most MAX_ACTION, the kernels built and not switched off by
    `use_kernels(False)`."""
    return (_enabled and action_size <= MAX_ACTION
            and all(t.is_cpu and t.dtype == torch.float32 for t in tensors)
            and available())


@contextlib.contextmanager
def use_kernels(enabled: bool):
    """Within this block, use the fused kernel (True, where available) or the torch path
    (False); for comparing the two in one process (tests, benchmarks)."""
    global _enabled
    previous, _enabled = _enabled, bool(enabled)
    try:
        yield
    finally:
        _enabled = previous


def _ptr(t: torch.Tensor | None) -> int | None:
    return None if t is None else t.data_ptr()


def _threads(K: int) -> int:
    return max(1, min(torch.get_num_threads(), K))


def _check(status: int, A: int) -> None:
    if status != 0:
        raise ValueError(f"the fused critic kernel handles action sizes 1..8, got {A}")


def critic_forward(z_t: torch.Tensor | None, a: torch.Tensor, u: torch.Tensor, c: torch.Tensor,
                   v: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """Q (K, B) of every head: `d_k + sum_h v_kh tanh([z_t]_hb + c_kh + (u_k a_k)_hb)`.
    `z_t` (H, B) or None; `a` (A, B) shared or (K, A, B) per head; all contiguous float32."""
    K, H, A = u.shape
    B = a.shape[-1]
    q = torch.empty(K, B)
    _check(_lib.critic_heads_forward(K, H, A, B, _ptr(z_t), a.data_ptr(), int(a.dim() == 3),
                                     u.data_ptr(), c.data_ptr(), v.data_ptr(), d.data_ptr(),
                                     q.data_ptr(), _threads(K)), A)
    return q


def critic_backward(z_t: torch.Tensor | None, a: torch.Tensor, u: torch.Tensor, c: torch.Tensor,
                    v: torch.Tensor, g: torch.Tensor, *, need_dz: bool, need_du: bool,
                    need_dc: bool, need_dv: bool, need_da: bool, d: torch.Tensor | None = None):
    """Gradients of `sum(g * Q)` (g: (K, B)) wrt z_t (H, B), u, c, v (the hidden layer's part
    of dv only) and the action (its own shape), None where not needed; with `d` given, also Q
    (K, B) itself from the same pass (`critic_forward`'s output), else None. Returns
    (q, dz, du, dc, dv, da)."""
    K, H, A = u.shape
    B = a.shape[-1]
    per_head = a.dim() == 3
    n = _threads(K)
    # One accumulator per thread for the outputs that sum over heads.
    dz = torch.zeros(n, H, B) if need_dz and z_t is not None else None
    if need_da:
        da = torch.empty(K, A, B) if per_head else torch.zeros(n, A, B)
    else:
        da = None
    q = torch.empty(K, B) if d is not None else None
    du = torch.empty(K, H, A) if need_du else None
    dc = torch.empty(K, H) if need_dc else None
    dv = torch.empty(K, H) if need_dv else None
    _check(_lib.critic_heads_backward(K, H, A, B, _ptr(z_t), a.data_ptr(), int(per_head),
                                      u.data_ptr(), c.data_ptr(), v.data_ptr(), _ptr(d), g.data_ptr(),
                                      _ptr(q), _ptr(dz), _ptr(du), _ptr(dc), _ptr(dv), _ptr(da), n), A)
    if dz is not None:
        dz = _sum_threads(dz)
    if da is not None and not per_head:
        da = _sum_threads(da)
    return q, dz, du, dc, dv, da


def _sum_threads(acc: torch.Tensor) -> torch.Tensor:
    """The sum of a kernel's per-thread accumulators (threads, ...), without a pass for one."""
    return acc[0] if acc.shape[0] == 1 else acc.sum(0)


def critic_td_step(z_t: torch.Tensor | None, a: torch.Tensor, u: torch.Tensor, c: torch.Tensor,
                   v: torch.Tensor, d: torch.Tensor, y: torch.Tensor, scale: float):
    """The critic step in one pass: Q (K, B) at the shared action a (A, B), the loss gradient
    g = scale (Q - y) (K, B) for TD targets y (K, B), and the gradients of `sum(g * Q)` wrt z_t,
    u, c and v (the hidden layer's part of dv), as `critic_backward` would return them from g,
    without recomputing the hidden layer. Returns (q, g, dz, du, dc, dv); all contiguous float32."""
    K, H, A = u.shape
    B = a.shape[-1]
    n = _threads(K)
    q, g = torch.empty(K, B), torch.empty(K, B)
    dz = torch.zeros(n, H, B) if z_t is not None else None
    du, dc, dv = torch.empty(K, H, A), torch.empty(K, H), torch.empty(K, H)
    scratch = torch.empty(n, H, min(B, _lib.critic_chunk()))
    _check(_lib.critic_heads_td_step(K, H, A, B, _ptr(z_t), a.data_ptr(), u.data_ptr(), c.data_ptr(),
                                     v.data_ptr(), d.data_ptr(), y.data_ptr(), float(scale), q.data_ptr(),
                                     g.data_ptr(), _ptr(dz), du.data_ptr(), dc.data_ptr(), dv.data_ptr(),
                                     scratch.data_ptr(), n), A)
    if dz is not None:
        dz = _sum_threads(dz)
    return q, g, dz, du, dc, dv


def _flat(t: torch.Tensor, dtype: torch.dtype, n: int, name: str) -> None:
    if t.dtype != dtype or t.device.type != "cpu" or not t.is_contiguous() or t.numel() != n:
        raise ValueError(f"{name} must be a contiguous {dtype} CPU tensor of {n} values, "
                         f"got {t.dtype} {tuple(t.shape)} on {t.device}")


def _pointers(tensors) -> ctypes.Array | None:
    """A C array of the tensors' data pointers (NULL for None); None if all are None."""
    if all(t is None for t in tensors):
        return None
    return (_P * len(tensors))(*map(_ptr, tensors))


class FusedAdam:
    """One Adam step (torch's formula) over a fixed list of float32 CPU parameters per C call,
    optionally with the soft target update of each in the same pass, and bfloat16 shadows (copies
    of a parameter or of its target, written in the same pass).

    The tensors given here (parameters, moments, targets, shadows) are held and addressed by
    pointer at every step: they must keep their storage (in-place updates and `copy_` are
    fine; replacing an optimiser's state tensors, as `load_state_dict` does, needs a new
    FusedAdam). Gradients come with each step and may be bfloat16 where the parameter has a
    shadow."""

    def __init__(self, params, exp_avgs, exp_avg_sqs, *, lrs, weight_decays, beta1: float, beta2: float,
                 eps: float, shadows=None, targets=None, tau: float = 0.0, target_shadows=None):
        n = len(params)
        shadows = list(shadows) if shadows is not None else [None] * n
        target_shadows = list(target_shadows) if target_shadows is not None else [None] * n
        lists = {"exp_avgs": exp_avgs, "exp_avg_sqs": exp_avg_sqs, "lrs": lrs, "weight_decays": weight_decays,
                 "shadows": shadows, "target_shadows": target_shadows}
        if targets is not None:
            lists["targets"] = targets
        for name, values in lists.items():
            if len(values) != n:
                raise ValueError(f"FusedAdam needs one of {name} per parameter ({n}), got {len(values)}")
        if targets is not None and not 0.0 <= tau < 0.5:
            raise ValueError(f"tau must be in [0, 0.5), got {tau}")
        if targets is None and any(t is not None for t in target_shadows):
            raise ValueError("FusedAdam target_shadows need targets")
        for j, p in enumerate(params):
            size = p.numel()
            _flat(p, torch.float32, size, f"params[{j}]")
            _flat(exp_avgs[j], torch.float32, size, f"exp_avgs[{j}]")
            _flat(exp_avg_sqs[j], torch.float32, size, f"exp_avg_sqs[{j}]")
            if targets is not None:
                _flat(targets[j], torch.float32, size, f"targets[{j}]")
            for name, sh in (("shadows", shadows[j]), ("target_shadows", target_shadows[j])):
                if sh is not None:
                    _flat(sh, torch.bfloat16, size, f"{name}[{j}]")
        self._keep = (list(params), list(exp_avgs), list(exp_avg_sqs), targets, shadows, target_shadows)
        self.sizes = [p.numel() for p in params]
        self.shadowed = [sh is not None for sh in shadows]
        self._c = dict(
            count=n, sizes=(ctypes.c_long * n)(*self.sizes), p=_pointers(params), m=_pointers(exp_avgs),
            v=_pointers(exp_avg_sqs), lr=(ctypes.c_double * n)(*map(float, lrs)),
            wd=(ctypes.c_double * n)(*map(float, weight_decays)), shadow=_pointers(shadows),
            t=None if targets is None else _pointers(targets), t_shadow=_pointers(target_shadows))
        self.beta1, self.beta2, self.eps, self.tau = float(beta1), float(beta2), float(eps), float(tau)
        # The gradients' pointer arrays, filled at each step (NULL where the other one is used).
        self._g32, self._g16 = (_P * n)(), (_P * n)()
        self._grads: list = [None] * n

    def step(self, grads, step: float) -> None:
        """One step from `grads` (one per parameter, float32, or bfloat16 where the parameter has
        a shadow); `step` is every parameter's step count, this step included."""
        c, g32, g16 = self._c, self._g32, self._g16
        for j, g in enumerate(grads):
            # The checks of `_flat`, inlined: this runs for every parameter at every update.
            if not g.is_contiguous():
                g = g.contiguous()  # a strided view (the torch path's dU) is copied once
            lowp = g.dtype == torch.bfloat16 and self.shadowed[j]
            if (g.dtype != torch.float32 and not lowp) or not g.is_cpu or g.numel() != self.sizes[j]:
                _flat(g, torch.bfloat16 if self.shadowed[j] else torch.float32, self.sizes[j], f"grads[{j}]")
            self._grads[j] = g  # held until the call returns
            g32[j], g16[j] = (None, g.data_ptr()) if lowp else (g.data_ptr(), None)
        _lib.adam_soft_update(c["count"], c["sizes"], c["p"], g32, g16, c["m"], c["v"], float(step), c["lr"],
                              c["wd"], self.beta1, self.beta2, self.eps, c["shadow"], c["t"], self.tau,
                              c["t_shadow"], torch.get_num_threads())
        self._grads[:] = [None] * len(self._grads)


def actor_out_forward(x: torch.Tensor, b3: torch.Tensor, w4: torch.Tensor, b4: torch.Tensor,
                      keep_h3: bool = True) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The actor's layers 3-4 after its layer-3 product x (K*H, B), float32 or bfloat16:
    `h3 = tanh(x.float() + b3[:, None])` and `act = tanh(b4[..., None] + w4 @ h3.view(K, H, B))`
    in one pass (tanh within a few float ulps of torch's). b3 (K*H,), w4 (K, A, H), b4 (K, A)
    float32. Returns act (K, A, B) and h3 (K*H, B), or None for h3 without `keep_h3`."""
    K, A, H = w4.shape
    if x.dim() != 2 or x.dtype not in (torch.float32, torch.bfloat16):
        raise ValueError(f"x must be a 2-D float32 or bfloat16 tensor, got {x.dtype} {tuple(x.shape)}")
    B = x.shape[1]
    _flat(x, x.dtype, K * H * B, "x")
    _flat(b3, torch.float32, K * H, "b3")
    _flat(b4, torch.float32, K * A, "b4")
    _flat(w4, torch.float32, K * A * H, "w4")
    act = torch.empty(K, A, B)
    h3 = torch.empty(K * H, B) if keep_h3 else None
    bf16 = x.dtype == torch.bfloat16
    _lib.actor_out_forward(K, H, A, B, None if bf16 else x.data_ptr(), x.data_ptr() if bf16 else None,
                           b3.data_ptr(), w4.data_ptr(), b4.data_ptr(), _ptr(h3), act.data_ptr(), _threads(K))
    return act, h3


def actor_out_backward(g_act: torch.Tensor, act: torch.Tensor, h3: torch.Tensor, w4: torch.Tensor,
                       dtype: torch.dtype = torch.float32):
    """The gradients of `sum(g_act * act)` through `actor_out_forward`'s layers 4 and 3, in one
    pass: (g3, db3, dw4, db4) with the layer-3 gradient g3 = `((w4^T g_out) * (1 - h3^2))`
    (K*H, B) in `dtype` (float32, or bfloat16 for bf16 products), its row sums db3 (K*H,), dw4
    (K, A, H) and db4 (K, A) in float32, where g_out = g_act (1 - act^2). g_act, act (K, A, B),
    h3 (K*H, B), w4 (K, A, H) float32."""
    K, A, H = w4.shape
    B = act.shape[-1]
    if dtype not in (torch.float32, torch.bfloat16):
        raise ValueError(f"dtype must be float32 or bfloat16, got {dtype}")
    _flat(g_act, torch.float32, K * A * B, "g_act")
    _flat(act, torch.float32, K * A * B, "act")
    _flat(h3, torch.float32, K * H * B, "h3")
    _flat(w4, torch.float32, K * A * H, "w4")
    g3 = torch.empty(K * H, B, dtype=dtype)
    db3, dw4, db4 = torch.empty(K * H), torch.empty(K, A, H), torch.empty(K, A)
    g_out = torch.empty(K, A, B)
    bf16 = dtype == torch.bfloat16
    _lib.actor_out_backward(K, H, A, B, g_act.data_ptr(), act.data_ptr(), h3.data_ptr(), w4.data_ptr(),
                            g_out.data_ptr(), db4.data_ptr(), dw4.data_ptr(), None if bf16 else g3.data_ptr(),
                            g3.data_ptr() if bf16 else None, db3.data_ptr(), _threads(K))
    return g3, db3, dw4, db4


def tanh(x: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """`torch.tanh(x)` for a contiguous float32 tensor, within a few float ulps of it, into `out`
    (a new tensor, or `x` itself for in place)."""
    if not (x.is_contiguous() and usable(x)):
        raise ValueError(f"x must be a contiguous float32 CPU tensor (and the kernels built), got {x.dtype} "
                         f"on {x.device} of strides {x.stride()}")
    if out is None:
        out = torch.empty_like(x)
    elif out.shape != x.shape or not (out.is_contiguous() and usable(out)):
        raise ValueError("out must be a contiguous float32 CPU tensor of x's shape")
    elif out.data_ptr() != x.data_ptr() and out.untyped_storage().data_ptr() == x.untyped_storage().data_ptr():
        raise ValueError("out must be x itself or memory apart from x's (threads write it in slices)")
    _lib.tanh_forward(x.numel(), x.data_ptr(), out.data_ptr(), torch.get_num_threads())
    return out
