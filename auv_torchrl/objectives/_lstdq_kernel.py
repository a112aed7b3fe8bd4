"""One fused CPU op for the Sherman-Morrison LSTD-Q(lambda) transition (thesis 2.8.4, Algorithm 10, eqs. 2.50-2.51).

``torch.ops.auv_torchrl.lstdq_sm_step`` does, per run and in one pass over its D x D matrices (in L1), what
``LSTDQ(solver="sherman_morrison", kernel="torch")`` does with ~20 batched torch ops: the trace z <- lmbda z + phi_hat
(z = 0 at an episode start), A <- A + z d^T, b <- b + z r, the Sherman-Morrison update of A^-1 with its tiny-
denominator test, and tau = A^-1 b with one step of iterative refinement and the drift test. The op is
functional (it returns the new z, A, b, A_inv, inv_ok with tau and good: torch 2.13 cannot functionalise a mutating
custom op inside a ``while_loop`` body); ``lstdq_sm_step`` below copies the new state into the old tensors. The
refactorisation branch and the angle gate stay in torch.

The op is C++ (float64, CPU), built on first use by ``torch.utils.cpp_extension.load`` into the torch extensions
directory (cached there; rebuilt only when the source changes) and registered with ``torch.library`` (schema and CPU
kernel in C++, the fake impl here), so a compiled graph (a ``while_loop`` body, inductor's C++ wrapper) calls it
without a graph break. Without a working C++ compiler ``available()`` is False after one warning, and ``LSTDQ`` uses
its torch path.
"""

from __future__ import annotations

import functools
import hashlib
import os
import shutil
import warnings

import torch

NAME = "auv_torchrl_lstdq"
CFLAGS = ("-O3", "-march=native", "-fopenmp-simd", "-ffp-contract=off")
"""No fused multiply-adds: z, A, b come out bit for bit as the torch path's; the loops vectorise (omp simd)."""

SOURCE = r"""
#include <ATen/ATen.h>
#include <torch/library.h>
#include <cmath>
#include <vector>

namespace {

// y <- y + a x over D
template <int64_t DD>
inline void axpy(double* __restrict__ y, double a, const double* __restrict__ x, int64_t Drt) {
  const int64_t D = DD ? DD : Drt;
#pragma omp simd
  for (int64_t j = 0; j < D; ++j) y[j] += a * x[j];
}

typedef double v4 __attribute__((vector_size(32)));
inline v4 ld(const double* p) {
  v4 v;
  __builtin_memcpy(&v, p, sizeof v);
  return v;
}

// y = M x for a row-major M, D a multiple of 4: four-wide partial sums per row, then their sum
template <int64_t D>
inline void matvec_rows(double* __restrict__ y, const double* __restrict__ M, const double* __restrict__ x) {
  v4 xv[D / 4];
  for (int64_t k = 0; k < D / 4; ++k) xv[k] = ld(x + 4 * k);
  for (int64_t i = 0; i < D; ++i) {
    v4 acc = ld(M + i * D) * xv[0];
    for (int64_t k = 1; k < D / 4; ++k) acc += ld(M + i * D + 4 * k) * xv[k];
    y[i] = (acc[0] + acc[1]) + (acc[2] + acc[3]);
  }
}

// y = M x for M given as its transpose MT (rows of MT are columns of M): a sum of axpys, no horizontal reductions
template <int64_t DD>
inline void matvec_t(double* __restrict__ y, const double* __restrict__ MT, const double* __restrict__ x,
                     int64_t Drt) {
  const int64_t D = DD ? DD : Drt;
  for (int64_t i = 0; i < D; ++i) y[i] = 0.0;
  for (int64_t j = 0; j < D; ++j) axpy<DD>(y, x[j], MT + j * D, D);
}

// y = M x with M row-major (D a multiple of 4) or, else, from its transpose MT
template <int64_t DD>
inline void matvec(double* __restrict__ y, const double* M, const double* MT, const double* __restrict__ x,
                   int64_t D) {
  if constexpr (DD > 0 && DD % 4 == 0) matvec_rows<DD>(y, M, x);
  else matvec_t<DD>(y, MT, x, D);
}

template <int64_t DD>
void runs(int64_t N, int64_t Drt, const double* pz, const double* pA, const double* pb, const double* pAi,
          const double* pph, const double* pd, const double* pr, const bool* pok, const bool* pst, double* qz,
          double* qA, double* qb, double* qAi, double* ptau, bool* qok, bool* pgood, double lmbda, double rtol,
          double drift) {
  const int64_t D = DD ? DD : Drt;
  constexpr bool rows = DD > 0 && DD % 4 == 0;  // row-major products; else through the transposes AT, AiT
  std::vector<double> work(2 * D * D + 5 * D);
  double *AT = work.data(), *AiT = AT + D * D, *u = AiT + D * D, *v = u + D, *res = v + D, *delta = res + D;
  double* Az = delta + D;
  for (int64_t n = 0; n < N; ++n) {
    const double *zo = pz + n * D, *Ao = pA + n * D * D, *bo = pb + n * D, *Aio = pAi + n * D * D;
    const double *phn = pph + n * D, *dn = pd + n * D;
    double *zn = qz + n * D, *An = qA + n * D * D, *bn = qb + n * D, *Ai = qAi + n * D * D, *t = ptau + n * D;
    const double r = pr[n];
    // eqs. 2.50-2.51: z <- lmbda z + phi_hat (0 at a start), A <- A + z d^T (and its transpose), b <- b + z r
    for (int64_t i = 0; i < D; ++i) zn[i] = (pst[n] ? 0.0 : zo[i] * lmbda) + phn[i];
    for (int64_t i = 0; i < D; ++i) {
      const double zi = zn[i];
      for (int64_t j = 0; j < D; ++j) {
        const double a = Ao[i * D + j] + zi * dn[j];
        An[i * D + j] = a;
        if constexpr (!rows) AT[j * D + i] = a;
      }
      bn[i] = bo[i] + zi * r;
    }
    if constexpr (!rows)
      for (int64_t i = 0; i < D; ++i)
        for (int64_t j = 0; j < D; ++j) AiT[j * D + i] = Aio[i * D + j];
    // Sherman-Morrison: u = A^-1 z, v = A^-T d, s = d . u, A^-1 <- A^-1 - u v^T / (1 + s)
    matvec<DD>(u, Aio, AiT, zn, D);
    matvec_t<DD>(v, Aio, dn, D);
    double s = 0.0;
    for (int64_t i = 0; i < D; ++i) s += dn[i] * u[i];
    const double den = 1.0 + s;
    const bool ok = pok[n] && std::abs(den) > rtol * (1.0 + std::abs(s)) && std::isfinite(den);
    const double dv = ok ? den : 1.0;
    for (int64_t j = 0; j < D; ++j) v[j] /= dv;
    for (int64_t i = 0; i < D; ++i) {
#pragma omp simd
      for (int64_t j = 0; j < D; ++j) Ai[i * D + j] = Aio[i * D + j] - u[i] * v[j];
    }
    if constexpr (!rows)
      for (int64_t j = 0; j < D; ++j) {
#pragma omp simd
        for (int64_t i = 0; i < D; ++i) AiT[j * D + i] -= u[i] * v[j];  // the same numbers, transposed
      }
    qok[n] = ok;
    // tau = A^-1 b, refined once: tau += A^-1 (b - A tau); good = ok, finite, |correction| <= drift |tau|
    matvec<DD>(t, Ai, AiT, bn, D);
    matvec<DD>(Az, An, AT, t, D);
    for (int64_t i = 0; i < D; ++i) res[i] = bn[i] - Az[i];
    matvec<DD>(delta, Ai, AiT, res, D);
    bool finite = true;
    double dn2 = 0.0, tn2 = 0.0;
    for (int64_t i = 0; i < D; ++i) {
      t[i] += delta[i];
      finite = finite && std::isfinite(t[i]);
      dn2 += delta[i] * delta[i];
      tn2 += t[i] * t[i];
    }
    pgood[n] = ok && finite && std::sqrt(dn2) <= drift * std::sqrt(tn2);
  }
}

void check(const at::Tensor& t, const char* name, at::ScalarType dtype, int64_t numel) {
  TORCH_CHECK_TYPE(t.scalar_type() == dtype, name, ": expected ", dtype, ", got ", t.scalar_type());
  TORCH_CHECK_VALUE(t.device().is_cpu(), name, ": expected a CPU tensor, got ", t.device());
  TORCH_CHECK_VALUE(t.numel() == numel, name, ": expected ", numel, " elements, got shape ", t.sizes());
}

using T = at::Tensor;
std::tuple<T, T, T, T, T, T, T> lstdq_sm_step(
    const at::Tensor& z, const at::Tensor& A, const at::Tensor& b, const at::Tensor& A_inv, const at::Tensor& inv_ok,
    const at::Tensor& phi_hat, const at::Tensor& d, const at::Tensor& reward, const at::Tensor& start,
    double lmbda, double rtol, double drift) {
  TORCH_CHECK_VALUE(z.dim() >= 1, "z: expected [*B, D], got shape ", z.sizes());
  const int64_t D = z.size(-1), N = D ? z.numel() / D : 0;
  check(z, "z", at::kDouble, N * D);
  check(A, "A", at::kDouble, N * D * D);
  check(b, "b", at::kDouble, N * D);
  check(A_inv, "A_inv", at::kDouble, N * D * D);
  check(inv_ok, "inv_ok", at::kBool, N);
  check(phi_hat, "phi_hat", at::kDouble, N * D);
  check(d, "d", at::kDouble, N * D);
  check(reward, "reward", at::kDouble, N);
  check(start, "start", at::kBool, N);
  const at::Tensor zc = z.contiguous(), Ac = A.contiguous(), bc = b.contiguous(), Aic = A_inv.contiguous();
  const at::Tensor okc = inv_ok.contiguous(), ph = phi_hat.contiguous(), dd = d.contiguous();
  const at::Tensor rw = reward.contiguous(), st = start.contiguous();
  at::Tensor z1 = at::empty(z.sizes(), z.options()), A1 = at::empty(A.sizes(), A.options());
  at::Tensor b1 = at::empty(b.sizes(), b.options()), Ai1 = at::empty(A_inv.sizes(), A_inv.options());
  at::Tensor ok1 = at::empty(inv_ok.sizes(), inv_ok.options()), tau = at::empty(b.sizes(), b.options());
  at::Tensor good = at::empty(inv_ok.sizes(), inv_ok.options());
  const double *pz = zc.data_ptr<double>(), *pA = Ac.data_ptr<double>(), *pb = bc.data_ptr<double>();
  const double *pAi = Aic.data_ptr<double>(), *pph = ph.data_ptr<double>(), *pd = dd.data_ptr<double>();
  const double* pr = rw.data_ptr<double>();
  const bool *pok = okc.data_ptr<bool>(), *pst = st.data_ptr<bool>();
  double *qz = z1.data_ptr<double>(), *qA = A1.data_ptr<double>(), *qb = b1.data_ptr<double>();
  double *qAi = Ai1.data_ptr<double>(), *ptau = tau.data_ptr<double>();
  bool *qok = ok1.data_ptr<bool>(), *pgood = good.data_ptr<bool>();
#define RUNS(DD) \
  runs<DD>(N, D, pz, pA, pb, pAi, pph, pd, pr, pok, pst, qz, qA, qb, qAi, ptau, qok, pgood, lmbda, rtol, drift)
  switch (D) {  // the cart-pole's sizes unrolled, any other D at run time
    case 16: RUNS(16); break;
    case 15: RUNS(15); break;
    default: RUNS(0);
  }
  return {z1, A1, b1, Ai1, ok1, tau, good};
}

}  // namespace

TORCH_LIBRARY(auv_torchrl, m) {
  m.def("lstdq_sm_step(Tensor z, Tensor A, Tensor b, Tensor A_inv, Tensor inv_ok, Tensor phi_hat, Tensor d, "
        "Tensor reward, Tensor start, float lmbda, float rtol, float drift) "
        "-> (Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(auv_torchrl, CPU, m) { m.impl("lstdq_sm_step", &lstdq_sm_step); }
"""


@functools.cache
def available() -> bool:
    """Whether the op is there: built (the first call per source version, ~30 s) and loaded once per process; False,
    with one warning, where that fails (e.g. no C++ compiler)."""
    return _build()


def _build() -> bool:
    try:
        from torch.utils import cpp_extension

        _ninja_on_path()
        digest = hashlib.sha256((SOURCE + " ".join(CFLAGS)).encode()).hexdigest()[:12]
        name = f"{NAME}_{digest}"
        build = cpp_extension._get_build_directory(name, verbose=False)
        path = os.path.join(build, "lstdq_kernel.cpp")
        if not os.path.exists(path):
            with open(path + ".tmp", "w") as f:
                f.write(SOURCE)
            os.replace(path + ".tmp", path)
        cpp_extension.load(name, [path], extra_cflags=list(CFLAGS), is_python_module=False, verbose=False)
    except Exception as e:  # no compiler, no headers, a failed build: the torch path instead
        warnings.warn(
            f"auv_torchrl: the fused LSTD-Q kernel could not be built ({type(e).__name__}: {str(e)[:300]}); "
            f'LSTDQ uses its torch path (kernel="torch")',
            RuntimeWarning,
            stacklevel=3,
        )
        return False
    if not _FAKE:
        torch.library.register_fake("auv_torchrl::lstdq_sm_step", _fake)
        _FAKE.append(True)
    return True


def _ninja_on_path() -> None:
    """torch's build runs ``ninja`` from PATH: add the ``ninja`` package's (a dependency) where PATH has none (a
    venv's python run without activating the venv)."""
    if shutil.which("ninja") is None:
        try:
            import ninja
        except ImportError:
            return
        os.environ["PATH"] = ninja.BIN_DIR + os.pathsep + os.environ.get("PATH", "")


_FAKE: list = []  # the fake impl, registered once per process


def _fake(z, A, b, A_inv, inv_ok, phi_hat, d, reward, start, lmbda, rtol, drift):
    """Shapes and dtypes of the op's outputs (new z, A, b, A_inv, inv_ok, then tau like b, good like inv_ok)."""
    return tuple(x.new_empty(x.shape) for x in (z, A, b, A_inv, inv_ok, b, inv_ok))


def lstdq_sm_step(z, A, b, A_inv, inv_ok, phi_hat, d, reward, start, lmbda, rtol, drift):
    """The fused transition (see the module docstring): z, A, b, A_inv ``[*B, D(, D)]`` float64 and inv_ok ``[*B]``
    bool are updated in place; phi_hat, d ``[*B, D]``, reward ``[*B]`` float64, start ``[*B]`` bool. Returns
    (tau ``[*B, D]``, good ``[*B]``). Checks shapes and dtypes (naming the argument) before calling the op."""
    B, D = z.shape[:-1], z.shape[-1]
    for name, x, dtype, shape in (
        ("z", z, torch.float64, (*B, D)),
        ("A", A, torch.float64, (*B, D, D)),
        ("b", b, torch.float64, (*B, D)),
        ("A_inv", A_inv, torch.float64, (*B, D, D)),
        ("inv_ok", inv_ok, torch.bool, B),
        ("phi_hat", phi_hat, torch.float64, (*B, D)),
        ("d", d, torch.float64, (*B, D)),
        ("reward", reward, torch.float64, B),
        ("start", start, torch.bool, B),
    ):
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{name}: expected a tensor, got {type(x).__name__}")
        if x.dtype != dtype:
            raise TypeError(f"{name}: expected {dtype}, got {x.dtype}")
        if x.shape != shape:
            raise ValueError(f"{name}: expected shape {list(shape)}, got {list(x.shape)}")
        if x.device.type != "cpu":
            raise ValueError(f"{name}: the fused kernel is CPU only, got a tensor on {x.device}")
    *new, tau, good = torch.ops.auv_torchrl.lstdq_sm_step(
        z, A, b, A_inv, inv_ok, phi_hat, d, reward, start, float(lmbda), float(rtol), float(drift)
    )
    for old, x in zip((z, A, b, A_inv, inv_ok), new):
        old.copy_(x)
    return tau, good
