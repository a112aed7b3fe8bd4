"""One fused CPU op for the Sherman-Morrison LSTD-Q(lambda) solve (thesis 2.8.4, Algorithm 10, eqs. 2.50-2.51).

``torch.ops.auv_torchrl.lstdq_sm_step`` does, per run and in one pass over its D x D matrices (in L1), what
``LSTDQ(solver="sherman_morrison", kernel="torch")`` does with ~15 batched torch ops: from A and the kept inverse
M = c A^-1 (``LSTDQ.A_inv``, ``inv_scale`` c) before the transition and its accumulated z, d, b, the Sherman-
Morrison update of M for A + z d^T with its tiny-denominator test, and tau = (A + z d^T)^-1 b with one step of
iterative refinement and the drift test. It returns vectors only (u, v with c (A + z d^T)^-1 = M - u v^T, tau,
good): the new matrices stay in L1, and the caller writes A and M itself in the pass that forgets A (eq. 2.53) and
merges a refactorised inverse, so no D x D output is allocated and copied per step. The op is functional (torch
2.13 cannot functionalise a mutating custom op inside a ``while_loop`` body). The trace and b, the refactorisation
branch and the angle gate stay in torch.

The op is C++ (float64, CPU), built on first use by ``torch.utils.cpp_extension.load`` into the torch extensions
directory (cached there; rebuilt only when the source changes) and registered through torch's stable C++ API
(``torch/csrc/stable``: schema and CPU kernel in C++, the fake impl here), so a compiled graph (a ``while_loop`` body,
inductor's C++ wrapper) calls it without a graph break. The stable headers, not ATen's and ``torch/library.h``'s,
keep the build short on a fresh machine (a fraction of the full headers' compile time); its argument checks raise
c10's TypeError / ValueError (``c10/util/Exception.h``, light), as the Python entry's. Without a working C++
compiler ``available()`` is False after one warning, and ``LSTDQ`` uses its torch path.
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
#include <torch/csrc/stable/library.h>
#include <torch/csrc/stable/ops.h>
#include <torch/csrc/stable/tensor.h>
#include <c10/util/Exception.h>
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

typedef long long v4i __attribute__((vector_size(32)));

// y = M x for a row-major M, D a multiple of 4: four-wide partial sums per row, then their sum
// (a0 + a1) + (a2 + a3); four rows at a time, their partial sums transposed so that the four rows' final sums are
// the same adds done lane-wise (no horizontal reductions, the same numbers)
template <int64_t D>
__attribute__((always_inline)) inline void matvec_rows(double* __restrict__ y, const double* __restrict__ M,
                                                       const double* __restrict__ x) {
  v4 xv[D / 4];
  for (int64_t k = 0; k < D / 4; ++k) xv[k] = ld(x + 4 * k);
  for (int64_t i = 0; i < D; i += 4) {
    v4 acc[4];
    for (int r = 0; r < 4; ++r) {
      acc[r] = ld(M + (i + r) * D) * xv[0];
      for (int64_t k = 1; k < D / 4; ++k) acc[r] += ld(M + (i + r) * D + 4 * k) * xv[k];
    }
    const v4 t0 = __builtin_shuffle(acc[0], acc[1], (v4i){0, 4, 2, 6});  // (P0 Q0 P2 Q2)
    const v4 t1 = __builtin_shuffle(acc[0], acc[1], (v4i){1, 5, 3, 7});  // (P1 Q1 P3 Q3)
    const v4 t2 = __builtin_shuffle(acc[2], acc[3], (v4i){0, 4, 2, 6});  // (R0 S0 R2 S2)
    const v4 t3 = __builtin_shuffle(acc[2], acc[3], (v4i){1, 5, 3, 7});  // (R1 S1 R3 S3)
    const v4 l0 = __builtin_shuffle(t0, t2, (v4i){0, 1, 4, 5}), l2 = __builtin_shuffle(t0, t2, (v4i){2, 3, 6, 7});
    const v4 l1 = __builtin_shuffle(t1, t3, (v4i){0, 1, 4, 5}), l3 = __builtin_shuffle(t1, t3, (v4i){2, 3, 6, 7});
    const v4 out = (l0 + l1) + (l2 + l3);
    __builtin_memcpy(y + i, &out, sizeof out);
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
void runs(int64_t N, int64_t Drt, const double* pA, const double* pAi, const bool* pok, const double* pc,
          const double* pz, const double* pd, const double* pb, double* pvec, bool* pgood, double rtol, double drift) {
  const int64_t D = DD ? DD : Drt;
  constexpr bool rows = DD > 0 && DD % 4 == 0;  // row-major products; else through the transposes AT, AiT
  std::vector<double> work(4 * D * D + 2 * D);
  double *An = work.data(), *Ai = An + D * D, *AT = Ai + D * D, *AiT = AT + D * D, *res = AiT + D * D;
  double* Az = res + D;
  for (int64_t n = 0; n < N; ++n) {
    const double *Ao = pA + n * D * D, *Aio = pAi + n * D * D, *zn = pz + n * D, *dn = pd + n * D;
    const double *bn = pb + n * D, c = pc[n];
    double *u = pvec + 3 * n * D, *v = u + D, *t = v + D;
    // eq. 2.51's A + z d^T (and its transpose), in L1 only: the caller accumulates A itself
    for (int64_t i = 0; i < D; ++i) {
      const double zi = zn[i];
      for (int64_t j = 0; j < D; ++j) {
        const double a = Ao[i * D + j] + zi * dn[j];
        An[i * D + j] = a;
        if constexpr (!rows) AT[j * D + i] = a;
      }
    }
    if constexpr (!rows)
      for (int64_t i = 0; i < D; ++i)
        for (int64_t j = 0; j < D; ++j) AiT[j * D + i] = Aio[i * D + j];
    // Sherman-Morrison on the kept M = c A^-1: u = M z, v = M^T d, s = d . u (c times d^T A^-1 z),
    // M <- M - u v^T / (c + s), which is c (A + z d^T)^-1
    matvec<DD>(u, Aio, AiT, zn, D);
    matvec_t<DD>(v, Aio, dn, D);
    double s = 0.0;
    for (int64_t i = 0; i < D; ++i) s += dn[i] * u[i];
    const double den = c + s;
    const bool ok = pok[n] && c > 0.0 && std::abs(den) > rtol * (c + std::abs(s)) && std::isfinite(den);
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
    // tau = A^-1 b = M b / c, refined once: tau += M (b - A tau) / c; good = ok, finite, |correction| <= drift |tau|
    matvec<DD>(t, Ai, AiT, bn, D);
    for (int64_t i = 0; i < D; ++i) t[i] /= c;
    matvec<DD>(Az, An, AT, t, D);
    for (int64_t i = 0; i < D; ++i) res[i] = bn[i] - Az[i];
    double* delta = Az;  // (Az is read)
    matvec<DD>(delta, Ai, AiT, res, D);
    bool finite = true;
    double dn2 = 0.0, tn2 = 0.0;
    for (int64_t i = 0; i < D; ++i) {
      delta[i] /= c;
      t[i] += delta[i];
      finite = finite && std::isfinite(t[i]);
      dn2 += delta[i] * delta[i];
      tn2 += t[i] * t[i];
    }
    pgood[n] = ok && finite && std::sqrt(dn2) <= drift * std::sqrt(tn2);
  }
}

// runs(), for a row-major D (a multiple of 4), R runs at a time in lockstep: each phase of run n's transition sits
// next to the same phase of the other R - 1 runs, so their dependency chains (the products' sums, the dot products,
// the divisions) overlap; every run's arithmetic is the same, in the same order, as runs()'s.
template <int64_t D, int R>
inline void lockstep(int64_t n0, const double* pA, const double* pAi, const bool* pok, const double* pc,
                     const double* pz, const double* pd, const double* pb, double* pvec, bool* pgood, double rtol,
                     double drift) {
  alignas(64) double An[R][D * D], Ai[R][D * D], res[R][D], Az[R][D];
  const double *Ao[R], *Aio[R], *zn[R], *dn[R], *bn[R];
  double *u[R], *v[R], *t[R], s[R], c[R], dv[R], dn2[R], tn2[R];
  bool ok[R], finite[R];
  for (int r = 0; r < R; ++r) {
    const int64_t n = n0 + r;
    Ao[r] = pA + n * D * D, Aio[r] = pAi + n * D * D, zn[r] = pz + n * D, dn[r] = pd + n * D, bn[r] = pb + n * D;
    u[r] = pvec + 3 * n * D, v[r] = u[r] + D, t[r] = v[r] + D, c[r] = pc[n];
  }
  for (int r = 0; r < R; ++r)
    for (int64_t i = 0; i < D; ++i) {
      const double zi = zn[r][i];
#pragma omp simd
      for (int64_t j = 0; j < D; ++j) An[r][i * D + j] = Ao[r][i * D + j] + zi * dn[r][j];
    }
  for (int r = 0; r < R; ++r) matvec_rows<D>(u[r], Aio[r], zn[r]);
  for (int r = 0; r < R; ++r) matvec_t<D>(v[r], Aio[r], dn[r], D);
  for (int r = 0; r < R; ++r) s[r] = 0.0;
  for (int64_t i = 0; i < D; ++i)
    for (int r = 0; r < R; ++r) s[r] += dn[r][i] * u[r][i];
  for (int r = 0; r < R; ++r) {
    const double den = c[r] + s[r];
    ok[r] = pok[n0 + r] && c[r] > 0.0 && std::abs(den) > rtol * (c[r] + std::abs(s[r])) && std::isfinite(den);
    dv[r] = ok[r] ? den : 1.0;
  }
  for (int r = 0; r < R; ++r)
    for (int64_t j = 0; j < D; ++j) v[r][j] /= dv[r];
  for (int r = 0; r < R; ++r)
    for (int64_t i = 0; i < D; ++i) {
#pragma omp simd
      for (int64_t j = 0; j < D; ++j) Ai[r][i * D + j] = Aio[r][i * D + j] - u[r][i] * v[r][j];
    }
  for (int r = 0; r < R; ++r) matvec_rows<D>(t[r], Ai[r], bn[r]);
  for (int r = 0; r < R; ++r)
    for (int64_t i = 0; i < D; ++i) t[r][i] /= c[r];
  for (int r = 0; r < R; ++r) matvec_rows<D>(Az[r], An[r], t[r]);
  for (int r = 0; r < R; ++r)
    for (int64_t i = 0; i < D; ++i) res[r][i] = bn[r][i] - Az[r][i];
  for (int r = 0; r < R; ++r) matvec_rows<D>(Az[r], Ai[r], res[r]);  // delta, in Az (read)
  for (int r = 0; r < R; ++r) finite[r] = true, dn2[r] = 0.0, tn2[r] = 0.0;
  for (int64_t i = 0; i < D; ++i)
    for (int r = 0; r < R; ++r) {
      Az[r][i] /= c[r];
      t[r][i] += Az[r][i];
      finite[r] = finite[r] && std::isfinite(t[r][i]);
      dn2[r] += Az[r][i] * Az[r][i];
      tn2[r] += t[r][i] * t[r][i];
    }
  for (int r = 0; r < R; ++r) pgood[n0 + r] = ok[r] && finite[r] && std::sqrt(dn2[r]) <= drift * std::sqrt(tn2[r]);
}

template <int64_t D>
void runs_lockstep(int64_t N, const double* pA, const double* pAi, const bool* pok, const double* pc,
                   const double* pz, const double* pd, const double* pb, double* pvec, bool* pgood, double rtol,
                   double drift) {
  constexpr int R = 2;
  int64_t n = 0;
  for (; n + R <= N; n += R) lockstep<D, R>(n, pA, pAi, pok, pc, pz, pd, pb, pvec, pgood, rtol, drift);
  for (; n < N; ++n) lockstep<D, 1>(n, pA, pAi, pok, pc, pz, pd, pb, pvec, pgood, rtol, drift);
}

using torch::stable::Tensor;
using torch::headeronly::ScalarType;

const char* dtype_name(ScalarType t) {
  return t == ScalarType::Double ? "torch.float64" : t == ScalarType::Bool ? "torch.bool" : "another dtype";
}

// the argument named: TypeError for a dtype, ValueError for a device or a shape (as the Python entry's checks)
void check(const Tensor& t, const char* name, ScalarType dtype, int64_t numel) {
  TORCH_CHECK_TYPE(t.scalar_type() == dtype, name, ": expected ", dtype_name(dtype), ", got ",
                   dtype_name(t.scalar_type()));
  TORCH_CHECK_VALUE(t.is_cpu(), name, ": expected a CPU tensor");
  TORCH_CHECK_VALUE(t.numel() == numel, name, ": expected ", numel, " elements, got ", t.numel());
}

Tensor dense(const Tensor& t) { return t.is_contiguous() ? t : torch::stable::contiguous(t); }

// an uninitialised contiguous CPU tensor, by the C shim (what inductor's own C++ wrapper allocates with)
Tensor empty_cpu(const std::vector<int64_t>& shape, int32_t dtype) {
  std::vector<int64_t> strides(shape.size());
  int64_t stride = 1;
  for (size_t k = shape.size(); k-- > 0;) strides[k] = stride, stride *= shape[k];
  AtenTensorHandle handle = nullptr;
  TORCH_CHECK(aoti_torch_empty_strided(int64_t(shape.size()), shape.data(), strides.data(), dtype,
                                       aoti_torch_device_type_cpu(), 0, &handle) == AOTI_TORCH_SUCCESS,
              "lstdq_sm_step: could not allocate its outputs");
  return Tensor(handle);
}

std::tuple<Tensor, Tensor> lstdq_sm_step(Tensor A, Tensor A_inv, Tensor inv_ok, Tensor inv_scale, Tensor z,
                                         Tensor d, Tensor b, double rtol, double drift) {
  TORCH_CHECK_VALUE(z.dim() >= 1, "z: expected [*B, D], got a 0-d tensor");
  const int64_t D = z.size(-1), N = D ? z.numel() / D : 0;
  check(A, "A", ScalarType::Double, N * D * D);
  check(A_inv, "A_inv", ScalarType::Double, N * D * D);
  check(inv_ok, "inv_ok", ScalarType::Bool, N);
  check(inv_scale, "inv_scale", ScalarType::Double, N);
  check(z, "z", ScalarType::Double, N * D);
  check(d, "d", ScalarType::Double, N * D);
  check(b, "b", ScalarType::Double, N * D);
  const Tensor Ac = dense(A), Aic = dense(A_inv), okc = dense(inv_ok), cc = dense(inv_scale), zc = dense(z);
  const Tensor dc = dense(d), bc = dense(b);
  std::vector<int64_t> shape(z.sizes().begin(), z.sizes().end() - 1);
  const std::vector<int64_t> flags(shape);
  shape.push_back(3);
  shape.push_back(D);
  Tensor vec = empty_cpu(shape, aoti_torch_dtype_float64()), good = empty_cpu(flags, aoti_torch_dtype_bool());
  const double *pA = Ac.const_data_ptr<double>(), *pAi = Aic.const_data_ptr<double>();
  const double *pz = zc.const_data_ptr<double>(), *pd = dc.const_data_ptr<double>(), *pb = bc.const_data_ptr<double>();
  const bool* pok = okc.const_data_ptr<bool>();
  const double* pc = cc.const_data_ptr<double>();
  double* pvec = vec.mutable_data_ptr<double>();
  bool* pgood = good.mutable_data_ptr<bool>();
#define RUNS(DD) runs<DD>(N, D, pA, pAi, pok, pc, pz, pd, pb, pvec, pgood, rtol, drift)
  switch (D) {  // the cart-pole's sizes unrolled, any other D at run time
    case 16: runs_lockstep<16>(N, pA, pAi, pok, pc, pz, pd, pb, pvec, pgood, rtol, drift); break;
    case 15: RUNS(15); break;
    default: RUNS(0);
  }
  return {vec, good};
}

}  // namespace

STABLE_TORCH_LIBRARY(auv_torchrl, m) {
  m.def("lstdq_sm_step(Tensor A, Tensor A_inv, Tensor inv_ok, Tensor inv_scale, Tensor z, Tensor d, Tensor b, "
        "float rtol, float drift) -> (Tensor, Tensor)");
}

STABLE_TORCH_LIBRARY_IMPL(auv_torchrl, CPU, m) { m.impl("lstdq_sm_step", TORCH_BOX(&lstdq_sm_step)); }
"""


@functools.cache
def available() -> bool:
    """Whether the op is there: built (the first call per source version) and loaded once per process; False, with
    one warning, where that fails (e.g. no C++ compiler)."""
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


def _fake(A, A_inv, inv_ok, inv_scale, z, d, b, rtol, drift):
    """Shapes and dtypes of the op's outputs: the vectors ``[*B, 3, D]`` (u, v, tau) and good ``[*B]``."""
    return z.new_empty(*z.shape[:-1], 3, z.shape[-1]), inv_ok.new_empty(inv_ok.shape)


def lstdq_sm_step(A, A_inv, inv_ok, inv_scale, z, d, b, rtol, drift):
    """The fused Sherman-Morrison solve (see the module docstring) of one transition per run: A and A_inv = c A^-1
    ``[*B, D, D]`` float64 before the transition's rank-one update, inv_ok ``[*B]`` bool, inv_scale c ``[*B]``
    float64 (positive where inv_ok), and the transition's accumulated z, d = phi_hat - gamma phi_tilde and b
    ``[*B, D]`` float64. Returns (u = A_inv z, v = A_inv^T d / (c + d^T A_inv z), tau, good), so that
    c (A + z d^T)^-1 = A_inv - u v^T where the update is valid: the caller
    writes both matrices (fused with the forgetting and the merge of a refactorised inverse, no copy of the op's).
    Checks shapes and dtypes (naming the argument) before calling the op."""
    B, D = z.shape[:-1], z.shape[-1]
    for name, x, dtype, shape in (
        ("A", A, torch.float64, (*B, D, D)),
        ("A_inv", A_inv, torch.float64, (*B, D, D)),
        ("inv_ok", inv_ok, torch.bool, B),
        ("inv_scale", inv_scale, torch.float64, B),
        ("z", z, torch.float64, (*B, D)),
        ("d", d, torch.float64, (*B, D)),
        ("b", b, torch.float64, (*B, D)),
    ):
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{name}: expected a tensor, got {type(x).__name__}")
        if x.dtype != dtype:
            raise TypeError(f"{name}: expected {dtype}, got {x.dtype}")
        if x.shape != shape:
            raise ValueError(f"{name}: expected shape {list(shape)}, got {list(x.shape)}")
        if x.device.type != "cpu":
            raise ValueError(f"{name}: the fused kernel is CPU only, got a tensor on {x.device}")
    vec, good = torch.ops.auv_torchrl.lstdq_sm_step(A, A_inv, inv_ok, inv_scale, z, d, b, float(rtol), float(drift))
    u, v, tau = vec.unbind(-2)
    return u, v, tau, good
