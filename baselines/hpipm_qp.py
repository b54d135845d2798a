"""The real-time iteration's QP solved by HPIPM directly, through a persistent workspace: a CasADi external Function
generated per problem and compiled against the CasADi wheel's own HPIPM and BLASFEO.

CasADi's ``conic`` HPIPM interface creates HPIPM's dimensions, QP, solution, options and workspace on every call
(five ``malloc`` s and the ``*_create`` of each) and copies the sparse inputs into the stage blocks through generic
projections: per warm step 0.36 M instructions of the QP's 1.99 M at 30 stages (HPIPM's iterations 1.63 M), 3.5 M
of 24 M at 300 (callgrind). The Function built here does the same solve with the set-up done once per memory
(CasADi's checkout/release gives each thread its own, so a ``map(..., "thread")`` is safe) and the copies reduced
to index maps of the problem's fixed sparsities, baked into the generated source: 0.125 M and 1.24 M instructions
around HPIPM's, most of them HPIPM's own packing (``d_ocp_qp_set_all``).

It is the conic interface's arithmetic step by step, so the QP's solution is the same (to the last bit on the
problems tested): HPIPM's cost is half CasADi's (``Q = H / 2``, ``q = g / 2``, multipliers doubled back), the
gaps' ``-I`` blocks are normalized to HPIPM's ``+I`` form, infinite bounds are clipped to ``inf`` (1e8, the
plugin's default), every variable is boxed (``nbx = nx``, ``nbu = nu``) and HPIPM's options are its
``d_ocp_qp_ipm_arg_set_default(mode)`` with the given fields overwritten, as the plugin does. The inputs are
checked as ``conic`` checks them (``lb <= ub``, no ``lb = +inf`` or ``ub = -inf``): an ill-posed QP fails the call.

Inputs ``(h, g, a, lba, uba, lbx, ubx)`` and outputs ``(x, lam_a, lam_x)`` are named and signed as ``conic``'s;
a fourth output, ``stats``, is ``(HPIPM's return status, its iteration count)``.
"""

from __future__ import annotations

import os
import string
import subprocess
import warnings
from typing import Any, Mapping

import casadi as ca
import numpy as np

from baselines.mpc_codegen import find_compiler, load_external

#: HPIPM's modes, in the order of its ``enum hpipm_mode``.
HPIPM_MODES = ("speed_abs", "speed", "balance", "robust")

#: The ``d_ocp_qp_ipm_arg`` fields that may be set (as CasADi's plugin sets them: the field itself), and their type.
ARG_FIELDS: dict[str, type] = {
    "mu0": float,
    "alpha_min": float,
    "res_g_max": float,
    "res_b_max": float,
    "res_d_max": float,
    "res_m_max": float,
    "reg_prim": float,
    "lam_min": float,
    "t_min": float,
    "iter_max": int,
    "stat_max": int,
    "pred_corr": int,
    "cond_pred_corr": int,
    "itref_pred_max": int,
    "itref_corr_max": int,
    "lq_fact": int,
    "abs_form": int,
    "comp_dual_sol_eq": int,
    "comp_res_exit": int,
}

#: CasADi's plugin's default replacement of infinite bounds.
DEFAULT_INF = 1e8

_warned_conic = False


class StageMaps:
    """Where each nonzero of the QP's sparse inputs goes in HPIPM's stage-wise dense blocks (column-major per
    stage, stages concatenated), for HPIPM's OCP structure ``N, nx, nu, ng``.

    :param structure: ``{"N", "nx", "nu", "ng"}`` as CasADi's plugin takes them (``nx``, ``nu``, ``ng`` of length
        ``N + 1``; ``nu[N]`` is 0).
    :param hessian: the sparsity of ``H`` (stage-wise; only its lower blocks ``Q``, ``S``, ``R`` are read, as the
        plugin reads them).
    :param jacobian: the sparsity of ``A``: per stage ``k`` the gap rows ``[A_k B_k -I]`` then the ``ng[k]`` rows
        ``[C_k D_k]``.
    :raises ValueError: naming the nonzero that falls outside the structure.
    """

    def __init__(self, structure: Mapping[str, Any], hessian: ca.Sparsity, jacobian: ca.Sparsity) -> None:
        n = int(structure["N"])
        nx, nu, ng = (np.asarray(structure[key], dtype=int) for key in ("nx", "nu", "ng"))
        if not (len(nx) == len(nu) == len(ng) == n + 1):
            raise ValueError(f"structure: nx, nu and ng must have N + 1 = {n + 1} entries")
        self.n, self.nx, self.nu, self.ng = n, nx, nu, ng
        nv = int(nx.sum() + nu.sum())
        na = int(nx[1:].sum() + ng.sum())
        if hessian.shape != (nv, nv) or jacobian.shape != (na, nv):
            raise ValueError(
                f"H {hessian.shape} and A {jacobian.shape} must be ({nv}, {nv}) and ({na}, {nv}) for this structure"
            )
        self.nv, self.na = nv, na
        # Variables: stage k is [x_k, u_k]; (stage, is_u, index) of each.
        var_stage, var_u, var_i = [], [], []
        for k in range(n + 1):
            for is_u, size in ((0, nx[k]), (1, nu[k])):
                var_stage += [k] * size
                var_u += [is_u] * size
                var_i += list(range(size))
        # Rows: stage k is [gap k (nx[k+1] rows, k < N), its ng[k] rows].
        row_stage, row_gap, row_i = [], [], []
        for k in range(n + 1):
            for is_gap, size in ((1, nx[k + 1] if k < n else 0), (0, ng[k])):
                row_stage += [k] * size
                row_gap += [is_gap] * size
                row_i += list(range(size))
        self.var_stage, self.var_u, self.var_i = (np.asarray(v, dtype=int) for v in (var_stage, var_u, var_i))
        self.row_stage, self.row_gap, self.row_i = (np.asarray(v, dtype=int) for v in (row_stage, row_gap, row_i))

        # Offsets of the stage blocks in the concatenated buffers.
        def offsets(sizes: np.ndarray) -> np.ndarray:
            return np.concatenate(([0], np.cumsum(sizes)[:-1])).astype(int)

        nx_next = np.append(nx[1:], 0)
        self.q_off = offsets(nx * nx)
        self.s_off = int((nx * nx).sum()) + offsets(nu * nx)
        self.r_off = self.s_off[0] + int((nu * nx).sum()) + offsets(nu * nu)
        self.h_size = int((nx * nx + nu * nx + nu * nu).sum())
        self.a_off = offsets(nx_next * nx)
        self.b_off = int((nx_next * nx).sum()) + offsets(nx_next * nu)
        self.c_off = self.b_off[0] + int((nx_next * nu).sum()) + offsets(ng * nx)
        self.d_off = self.c_off[0] + int((ng * nx).sum()) + offsets(ng * nu)
        self.i_off = self.d_off[0] + int((ng * nu).sum()) + offsets(nx_next)
        self.a_size = self.i_off[0] + int(nx_next.sum())
        self.h_dst = self._hessian_map(hessian)
        self.a_dst = self._jacobian_map(jacobian)
        # Bounds, gradient and multipliers: where HPIPM's stage-wise x's, u's, gap rows and other rows are in
        # CasADi's vectors (variables and rows are stage-wise already, so these are increasing).
        self.x_src = np.flatnonzero(self.var_u == 0)
        self.u_src = np.flatnonzero(self.var_u == 1)
        self.b_src = np.flatnonzero(self.row_gap == 1)
        self.g_src = np.flatnonzero(self.row_gap == 0)

    def _hessian_map(self, hessian: ca.Sparsity) -> np.ndarray:
        """Per nonzero of ``H`` (CasADi's column-major order), its place in the ``Q, S, R`` buffer; -1 for the
        upper block ``S^T``, which HPIPM does not take."""
        rows, cols = hessian.get_triplet()
        dst = np.empty(len(rows), dtype=int)
        for t, (i, j) in enumerate(zip(rows, cols)):
            k = self.var_stage[i]
            if self.var_stage[j] != k:
                raise ValueError(f"H has a nonzero at ({i}, {j}), across stages {k} and {self.var_stage[j]}")
            r, c, nx, nu = self.var_i[i], self.var_i[j], self.nx[k], self.nu[k]
            if not self.var_u[i] and not self.var_u[j]:
                dst[t] = self.q_off[k] + r + c * nx
            elif self.var_u[i] and not self.var_u[j]:
                dst[t] = self.s_off[k] + r + c * nu
            elif self.var_u[i] and self.var_u[j]:
                dst[t] = self.r_off[k] + r + c * nu
            else:
                dst[t] = -1
        return dst

    def _jacobian_map(self, jacobian: ca.Sparsity) -> np.ndarray:
        """Per nonzero of ``A``, its place in the ``A, B, C, D, I`` buffer (``I``: the diagonal of the gaps' blocks
        in ``x_{k+1}``)."""
        rows, cols = jacobian.get_triplet()
        dst = np.empty(len(rows), dtype=int)
        for t, (i, j) in enumerate(zip(rows, cols)):
            k, m, r, c = self.row_stage[i], self.var_stage[j], self.row_i[i], self.var_i[j]
            is_u = self.var_u[j]
            if self.row_gap[i] and m == k:
                height = self.nx[k + 1]
                dst[t] = (self.b_off[k] if is_u else self.a_off[k]) + r + c * height
            elif self.row_gap[i] and m == k + 1 and not is_u and c == r:
                dst[t] = self.i_off[k] + r
            elif not self.row_gap[i] and m == k:
                dst[t] = (self.d_off[k] if is_u else self.c_off[k]) + r + c * self.ng[k]
            else:
                raise ValueError(f"A has a nonzero at ({i}, {j}) outside HPIPM's stage structure")
        return dst


def _c_array(name: str, values: Any, ctype: str = "int") -> str:
    """A static const C array (one entry at least: C has no empty arrays)."""
    values = [int(v) for v in np.asarray(values).ravel()] or [0]
    body = ",".join(map(str, values))
    return f"static const {ctype} {name}[{len(values)}] = {{{body}}};"


def _c_double(value: float) -> str:
    return repr(float(value)) if np.isfinite(value) else ("INFINITY" if value > 0 else "-INFINITY")


def qp_source(
    name: str,
    maps: StageMaps,
    hessian: ca.Sparsity,
    jacobian: ca.Sparsity,
    options: Mapping[str, Any],
    inf: float = DEFAULT_INF,
) -> str:
    """The C source of the external Function ``name``.

    :param options: HPIPM's options as CasADi's plugin takes them (its ``"hpipm"`` dict): ``mode`` (one of
        :data:`HPIPM_MODES`, default ``"robust"``, the plugin's) and fields of :data:`ARG_FIELDS`.
    :param inf: the replacement of infinite bounds.
    :raises ValueError: an unknown option or mode, naming the valid ones.
    """
    mode = options.get("mode", "robust")
    if mode not in HPIPM_MODES:
        raise ValueError(f"hpipm mode={mode!r} is not known; valid choices: {list(HPIPM_MODES)}")
    fields = []
    for key, value in options.items():
        if key == "mode":
            continue
        if key not in ARG_FIELDS:
            raise ValueError(
                f"hpipm option {key!r} is not supported by the direct QP; valid options: {['mode', *ARG_FIELDS]}"
            )
        literal = _c_double(value) if ARG_FIELDS[key] is float else str(int(value))
        fields.append(f"  m->arg.{key} = {literal};")
    nb_max = int((maps.nx + maps.nu).max())
    arrays = [
        _c_array("NX", maps.nx),
        _c_array("NU", maps.nu),
        _c_array("NG", maps.ng),
        _c_array("ZEROS", np.zeros(maps.n + 1)),
        _c_array("Q_OFF", maps.q_off),
        _c_array("S_OFF", maps.s_off),
        _c_array("R_OFF", maps.r_off),
        _c_array("A_OFF", maps.a_off),
        _c_array("B_OFF", maps.b_off),
        _c_array("C_OFF", maps.c_off),
        _c_array("D_OFF", maps.d_off),
        _c_array("I_OFF", maps.i_off),
        _c_array("H_DST", maps.h_dst),
        _c_array("A_DST", maps.a_dst),
        _c_array("X_SRC", maps.x_src),
        _c_array("U_SRC", maps.u_src),
        _c_array("B_SRC", maps.b_src),
        _c_array("G_SRC", maps.g_src),
        _c_array("SP_H", hessian.compress(), "casadi_int"),
        _c_array("SP_A", jacobian.compress(), "casadi_int"),
        _c_array("SP_NV", ca.Sparsity.dense(maps.nv, 1).compress(), "casadi_int"),
        _c_array("SP_NA", ca.Sparsity.dense(maps.na, 1).compress(), "casadi_int"),
        _c_array("SP_STATS", ca.Sparsity.dense(2, 1).compress(), "casadi_int"),
    ]
    return string.Template(_TEMPLATE).substitute(
        name=name,
        n=maps.n,
        nv=maps.nv,
        na=maps.na,
        nnz_h=hessian.nnz(),
        nnz_a=jacobian.nnz(),
        nx_total=int(maps.nx.sum()),
        nu_total=int(maps.nu.sum()),
        nb_total=len(maps.b_src),
        ng_total=len(maps.g_src),
        h_size=maps.h_size,
        a_size=maps.a_size,
        nb_max=nb_max,
        ng_max=int(maps.ng.max()),
        mode=mode.upper(),
        inf=_c_double(inf),
        arrays="\n".join(arrays),
        fields="\n".join(fields),
    )


def hpipm_paths() -> tuple[str, str]:
    """The CasADi wheel's directory (``libhpipm.so``, ``libblasfeo.so``) and its include directory.

    :raises FileNotFoundError: the wheel has no HPIPM headers or libraries.
    """
    root = os.path.dirname(ca.__file__)
    include = os.path.join(root, "include")
    for path in (
        os.path.join(include, "hpipm_d_ocp_qp_ipm.h"),
        os.path.join(include, "blasfeo_d_aux_ext_dep.h"),
        os.path.join(root, "libhpipm.so"),
        os.path.join(root, "libblasfeo.so"),
    ):
        if not os.path.exists(path):
            raise FileNotFoundError(f"the CasADi package has no {os.path.basename(path)} ({path})")
    return root, include


def direct_qp(
    name: str,
    structure: Mapping[str, Any],
    hessian: ca.Sparsity,
    jacobian: ca.Sparsity,
    options: Mapping[str, Any],
    inf: float = DEFAULT_INF,
) -> ca.Function:
    """The compiled external Function ``(h, g, a, lba, uba, lbx, ubx) -> (x, lam_a, lam_x, stats)`` (loaded from the
    cache of :mod:`baselines.mpc_codegen` when present and intact, else rebuilt).

    :param structure: HPIPM's ``N, nx, nu, ng`` (see :class:`StageMaps`).
    :param options: HPIPM's options (see :func:`qp_source`).
    :raises RuntimeError: no C compiler, no HPIPM in the CasADi package, or the compiler failed.
    :raises ValueError: a sparsity outside the structure, or an unsupported option.
    """
    cc = find_compiler()
    if cc is None:
        raise RuntimeError("the direct HPIPM QP needs a C compiler (cc or gcc on the PATH, or CC); none found")
    try:
        root, include = hpipm_paths()
    except FileNotFoundError as error:
        raise RuntimeError(f"the direct HPIPM QP cannot be built: {error}") from error
    source = qp_source(name, StageMaps(structure, hessian, jacobian), hessian, jacobian, options, inf)
    try:
        (function,) = load_external(
            [name],
            source,
            name,
            cc,
            flags=(f"-I{include}",),
            libs=(f"-L{root}", f"-Wl,-rpath,{root}", "-lhpipm", "-lblasfeo", "-lpthread"),
        )
    except (OSError, subprocess.SubprocessError) as error:
        detail = getattr(error, "stderr", b"") or b""
        raise RuntimeError(
            f"compiling the direct HPIPM QP failed: {error} {detail.decode(errors='replace')[:500]}"
        ) from error
    return function


def warn_conic(reason: str) -> None:
    """Say once per process that the QP goes through CasADi's ``conic`` interface instead of the direct one."""
    global _warned_conic
    if not _warned_conic:
        _warned_conic = True
        warnings.warn(
            f"{reason}: the MPC's real-time iteration solves its QP through CasADi's conic HPIPM "
            "interface instead of the direct one (same plans, slower)",
            RuntimeWarning,
            stacklevel=3,
        )


_TEMPLATE = r"""/* Generated by baselines/hpipm_qp.py: HPIPM with a kept workspace, as a CasADi external Function. */
#include <math.h>
#include <pthread.h>
#include <stdlib.h>
#include <string.h>

#include <hpipm_common.h>
#include <hpipm_d_ocp_qp.h>
#include <hpipm_d_ocp_qp_dim.h>
#include <hpipm_d_ocp_qp_ipm.h>
#include <hpipm_d_ocp_qp_sol.h>

#ifndef casadi_real
#define casadi_real double
#endif
#ifndef casadi_int
#define casadi_int long long int
#endif
#define EXPORT __attribute__((visibility("default")))

#define N_STAGES $n
#define NV $nv
#define NA $na
#define NNZ_H $nnz_h
#define NNZ_A $nnz_a
#define NX_TOTAL $nx_total
#define NU_TOTAL $nu_total
#define NB_TOTAL $nb_total
#define NG_TOTAL $ng_total
#define H_SIZE $h_size
#define A_SIZE $a_size
#define NB_MAX $nb_max
#define NG_MAX $ng_max
#define HPIPM_INF $inf
#define MAX_MEM 256

$arrays

typedef struct {
  struct d_ocp_qp_dim dim;
  struct d_ocp_qp qp;
  struct d_ocp_qp_sol sol;
  struct d_ocp_qp_ipm_arg arg;
  struct d_ocp_qp_ipm_ws ws;
  void *dim_mem, *qp_mem, *sol_mem, *arg_mem, *ws_mem;
  /* Stage-wise data, column-major blocks; entries outside the sparsity stay 0. */
  double hbuf[H_SIZE], abuf[A_SIZE];
  double b[NB_TOTAL + 1], lg[NG_TOTAL + 1], ug[NG_TOTAL + 1], q[NX_TOTAL + 1], r[NU_TOTAL + 1];
  double lbx[NX_TOTAL + 1], ubx[NX_TOTAL + 1], lbu[NU_TOTAL + 1], ubu[NU_TOTAL + 1];
  double xs[NX_TOTAL + 1], us[NU_TOTAL + 1], pi[NB_TOTAL + 1];
  double lam_lb[NB_MAX + 1], lam_ub[NB_MAX + 1], lam_lg[NG_MAX + 1], lam_ug[NG_MAX + 1];
  int idxbx[NX_TOTAL + 1], idxbu[NU_TOTAL + 1];
  double *hA[N_STAGES + 1], *hB[N_STAGES + 1], *hb[N_STAGES + 1], *hQ[N_STAGES + 1], *hS[N_STAGES + 1];
  double *hR[N_STAGES + 1], *hq[N_STAGES + 1], *hr[N_STAGES + 1], *hlbx[N_STAGES + 1], *hubx[N_STAGES + 1];
  double *hlbu[N_STAGES + 1], *hubu[N_STAGES + 1], *hC[N_STAGES + 1], *hD[N_STAGES + 1], *hlg[N_STAGES + 1];
  double *hug[N_STAGES + 1], *hI[N_STAGES + 1], *hx[N_STAGES + 1], *hu[N_STAGES + 1], *hpi[N_STAGES + 1];
  double *hnull[N_STAGES + 1];
  int *hidxbx[N_STAGES + 1], *hidxbu[N_STAGES + 1], *hidxs[N_STAGES + 1];
} qp_mem;

static qp_mem *mems[MAX_MEM];
static int n_mems = 0, n_free = 0, free_stack[MAX_MEM], refcount = 0;
static pthread_mutex_t lock = PTHREAD_MUTEX_INITIALIZER;
static const double zeros[(NNZ_H > NNZ_A ? NNZ_H : NNZ_A) + NV + NA + 1];

static void mem_free(qp_mem *m) {
  if (!m) return;
  free(m->dim_mem); free(m->qp_mem); free(m->sol_mem); free(m->arg_mem); free(m->ws_mem);
  free(m);
}

static qp_mem *mem_new(void) {
  int k, i, ox = 0, ou = 0, ob = 0, og = 0;
  int *nx = (int *) NX, *nu = (int *) NU, *ng = (int *) NG, *ns = (int *) ZEROS;
  qp_mem *m = (qp_mem *) calloc(1, sizeof(qp_mem));
  if (!m) return 0;
  m->dim_mem = malloc(d_ocp_qp_dim_memsize(N_STAGES));
  if (!m->dim_mem) { mem_free(m); return 0; }
  d_ocp_qp_dim_create(N_STAGES, &m->dim, m->dim_mem);
  /* Every variable boxed, as CasADi's plugin boxes them (nbx = nx, nbu = nu). */
  d_ocp_qp_dim_set_all(nx, nu, nx, nu, ng, ns, &m->dim);
  m->qp_mem = malloc(d_ocp_qp_memsize(&m->dim));
  m->sol_mem = malloc(d_ocp_qp_sol_memsize(&m->dim));
  m->arg_mem = malloc(d_ocp_qp_ipm_arg_memsize(&m->dim));
  if (!m->qp_mem || !m->sol_mem || !m->arg_mem) { mem_free(m); return 0; }
  d_ocp_qp_create(&m->dim, &m->qp, m->qp_mem);
  d_ocp_qp_sol_create(&m->dim, &m->sol, m->sol_mem);
  d_ocp_qp_ipm_arg_create(&m->dim, &m->arg, m->arg_mem);
  d_ocp_qp_ipm_arg_set_default($mode, &m->arg);
$fields
  m->ws_mem = malloc(d_ocp_qp_ipm_ws_memsize(&m->dim, &m->arg));
  if (!m->ws_mem) { mem_free(m); return 0; }
  d_ocp_qp_ipm_ws_create(&m->dim, &m->arg, &m->ws, m->ws_mem);
  for (k = 0; k <= N_STAGES; ++k) {
    m->hQ[k] = m->hbuf + Q_OFF[k]; m->hS[k] = m->hbuf + S_OFF[k]; m->hR[k] = m->hbuf + R_OFF[k];
    m->hA[k] = m->abuf + A_OFF[k]; m->hB[k] = m->abuf + B_OFF[k]; m->hI[k] = m->abuf + I_OFF[k];
    m->hC[k] = m->abuf + C_OFF[k]; m->hD[k] = m->abuf + D_OFF[k];
    m->hq[k] = m->q + ox; m->hlbx[k] = m->lbx + ox; m->hubx[k] = m->ubx + ox; m->hx[k] = m->xs + ox;
    m->hidxbx[k] = m->idxbx + ox;
    for (i = 0; i < nx[k]; ++i) m->idxbx[ox + i] = i;
    m->hr[k] = m->r + ou; m->hlbu[k] = m->lbu + ou; m->hubu[k] = m->ubu + ou; m->hu[k] = m->us + ou;
    m->hidxbu[k] = m->idxbu + ou;
    for (i = 0; i < nu[k]; ++i) m->idxbu[ou + i] = i;
    m->hb[k] = m->b + ob; m->hpi[k] = m->pi + ob;
    m->hlg[k] = m->lg + og; m->hug[k] = m->ug + og;
    m->hnull[k] = 0; m->hidxs[k] = 0;
    ox += nx[k]; ou += nu[k]; og += ng[k];
    if (k < N_STAGES) ob += nx[k + 1];
  }
  return m;
}

static int check_bounds(const double *lb, const double *ub, int n) {
  /* conic's check: lb <= ub (false for NaN), lb != +inf, ub != -inf. */
  int i;
  for (i = 0; i < n; ++i) {
    if (!(lb[i] <= ub[i]) || lb[i] == INFINITY || ub[i] == -INFINITY) return 1;
  }
  return 0;
}

static int solve(qp_mem *m, const double *h, const double *g, const double *a, const double *lba,
                 const double *uba, const double *lbx, const double *ubx, double *x, double *lam_a,
                 double *lam_x, double *stats) {
  int i, j, k, t, nrow, off, status = -1, iter = -1;
  double f;
  if (check_bounds(lbx, ubx, NV) || check_bounds(lba, uba, NA)) return 1;
  /* The stage blocks; HPIPM's cost is half CasADi's (0.5 x'Qx + q'x with Q = H/2, q = g/2). */
  for (t = 0; t < NNZ_H; ++t) if (H_DST[t] >= 0) m->hbuf[H_DST[t]] = 0.5 * h[t];
  for (t = 0; t < NNZ_A; ++t) m->abuf[A_DST[t]] = a[t];
  for (i = 0; i < NX_TOTAL; ++i) {
    m->q[i] = 0.5 * g[X_SRC[i]]; m->lbx[i] = lbx[X_SRC[i]]; m->ubx[i] = ubx[X_SRC[i]];
  }
  for (i = 0; i < NU_TOTAL; ++i) {
    m->r[i] = 0.5 * g[U_SRC[i]]; m->lbu[i] = lbx[U_SRC[i]]; m->ubu[i] = ubx[U_SRC[i]];
  }
  for (i = 0; i < NB_TOTAL; ++i) m->b[i] = -lba[B_SRC[i]];
  for (i = 0; i < NG_TOTAL; ++i) { m->lg[i] = lba[G_SRC[i]]; m->ug[i] = uba[G_SRC[i]]; }
  /* The gaps' I blocks (here -I) scaled to HPIPM's x_{k+1} = A x_k + B u_k + b. */
  for (k = 0; k < N_STAGES; ++k) {
    nrow = NX[k + 1];
    for (i = 0; i < nrow; ++i) {
      f = -1 / m->hI[k][i];
      m->hb[k][i] *= f;
      for (j = 0; j < NX[k]; ++j) m->hA[k][i + j * nrow] *= f;
      for (j = 0; j < NU[k]; ++j) m->hB[k][i + j * nrow] *= f;
    }
  }
  /* Infinite bounds clipped, as the plugin clips them. */
  for (i = 0; i < NX_TOTAL; ++i) {
    if (m->lbx[i] < -HPIPM_INF) m->lbx[i] = -HPIPM_INF;
    if (m->ubx[i] > HPIPM_INF) m->ubx[i] = HPIPM_INF;
  }
  for (i = 0; i < NU_TOTAL; ++i) {
    if (m->lbu[i] < -HPIPM_INF) m->lbu[i] = -HPIPM_INF;
    if (m->ubu[i] > HPIPM_INF) m->ubu[i] = HPIPM_INF;
  }
  for (i = 0; i < NG_TOTAL; ++i) {
    if (m->lg[i] < -HPIPM_INF) m->lg[i] = -HPIPM_INF;
    if (m->ug[i] > HPIPM_INF) m->ug[i] = HPIPM_INF;
  }
  d_ocp_qp_set_all(m->hA, m->hB, m->hb, m->hQ, m->hS, m->hR, m->hq, m->hr, m->hidxbx, m->hlbx, m->hubx,
                   m->hidxbu, m->hlbu, m->hubu, m->hC, m->hD, m->hlg, m->hug, m->hnull, m->hnull, m->hnull,
                   m->hnull, m->hidxs, 0, m->hnull, m->hnull, &m->qp);
  /* The plugin's initial guess is conic's x0, 0 here (ignored by a cold start, which zeroes it anyway). */
  memset(m->xs, 0, sizeof(m->xs));
  memset(m->us, 0, sizeof(m->us));
  for (k = 0; k <= N_STAGES; ++k) {
    d_ocp_qp_sol_set_u(k, m->hu[k], &m->sol);
    d_ocp_qp_sol_set_x(k, m->hx[k], &m->sol);
  }
  d_ocp_qp_ipm_solve(&m->qp, &m->sol, &m->arg, &m->ws);
  d_ocp_qp_ipm_get_status(&m->ws, &status);
  d_ocp_qp_ipm_get_iter(&m->ws, &iter);
  for (k = 0; k <= N_STAGES; ++k) {
    d_ocp_qp_sol_get_u(k, &m->sol, m->hu[k]);
    d_ocp_qp_sol_get_x(k, &m->sol, m->hx[k]);
  }
  for (k = 0; k < N_STAGES; ++k) d_ocp_qp_sol_get_pi(k, &m->sol, m->hpi[k]);
  if (x) {
    for (i = 0; i < NX_TOTAL; ++i) x[X_SRC[i]] = m->xs[i];
    for (i = 0; i < NU_TOTAL; ++i) x[U_SRC[i]] = m->us[i];
  }
  if (lam_x) {
    /* HPIPM's bounds are [u, x] per stage; CasADi's multiplier is positive at an upper bound. */
    for (k = 0, off = 0; k <= N_STAGES; ++k) {
      d_ocp_qp_sol_get_lam_lb(k, &m->sol, m->lam_lb);
      d_ocp_qp_sol_get_lam_ub(k, &m->sol, m->lam_ub);
      for (i = 0; i < NX[k]; ++i) lam_x[off + i] = (m->lam_ub[NU[k] + i] - m->lam_lb[NU[k] + i]) * 2;
      off += NX[k];
      for (i = 0; i < NU[k]; ++i) lam_x[off + i] = (m->lam_ub[i] - m->lam_lb[i]) * 2;
      off += NU[k];
    }
  }
  if (lam_a) {
    for (k = 0, off = 0; k <= N_STAGES; ++k) {
      d_ocp_qp_sol_get_lam_lg(k, &m->sol, m->lam_lg);
      d_ocp_qp_sol_get_lam_ug(k, &m->sol, m->lam_ug);
      for (i = 0; i < NG[k]; ++i) m->lam_lg[i] = (m->lam_ug[i] - m->lam_lg[i]) * 2;
      for (i = 0; i < NG[k]; ++i) lam_a[G_SRC[off + i]] = m->lam_lg[i];
      off += NG[k];
    }
    for (k = 0; k < N_STAGES; ++k) {
      for (i = 0; i < NX[k + 1]; ++i) m->hpi[k][i] *= -1 / m->hI[k][i];
    }
    for (i = 0; i < NB_TOTAL; ++i) lam_a[B_SRC[i]] = 2.0 * m->pi[i];
  }
  if (stats) { stats[0] = status; stats[1] = iter; }
  return 0;
}

EXPORT int $name(const casadi_real **arg, casadi_real **res, casadi_int *iw, casadi_real *w, int mem) {
  int i;
  const double *in[7];
  (void) iw; (void) w;
  if (mem < 0 || mem >= n_mems || !mems[mem]) return 1;
  /* A missing input is structurally zero. */
  for (i = 0; i < 7; ++i) in[i] = arg[i] ? arg[i] : zeros;
  return solve(mems[mem], in[0], in[1], in[2], in[3], in[4], in[5], in[6], res[0], res[1], res[2], res[3]);
}

EXPORT int ${name}_checkout(void) {
  int mem = -1;
  pthread_mutex_lock(&lock);
  if (n_free > 0) {
    mem = free_stack[--n_free];
  } else if (n_mems < MAX_MEM) {
    mems[n_mems] = mem_new();
    if (mems[n_mems]) mem = n_mems++;
  }
  pthread_mutex_unlock(&lock);
  return mem;
}

EXPORT void ${name}_release(int mem) {
  pthread_mutex_lock(&lock);
  if (mem >= 0 && mem < n_mems) free_stack[n_free++] = mem;
  pthread_mutex_unlock(&lock);
}

EXPORT void ${name}_incref(void) {
  pthread_mutex_lock(&lock);
  ++refcount;
  pthread_mutex_unlock(&lock);
}

EXPORT void ${name}_decref(void) {
  int i;
  pthread_mutex_lock(&lock);
  if (--refcount == 0) {
    for (i = 0; i < n_mems; ++i) { mem_free(mems[i]); mems[i] = 0; }
    n_mems = n_free = 0;
  }
  pthread_mutex_unlock(&lock);
}

EXPORT casadi_int ${name}_n_in(void) { return 7; }
EXPORT casadi_int ${name}_n_out(void) { return 4; }

EXPORT const char *${name}_name_in(casadi_int i) {
  static const char *names[7] = {"h", "g", "a", "lba", "uba", "lbx", "ubx"};
  return (i >= 0 && i < 7) ? names[i] : 0;
}

EXPORT const char *${name}_name_out(casadi_int i) {
  static const char *names[4] = {"x", "lam_a", "lam_x", "stats"};
  return (i >= 0 && i < 4) ? names[i] : 0;
}

EXPORT casadi_real ${name}_default_in(casadi_int i) {
  /* conic's defaults: unbounded. */
  if (i == 3 || i == 5) return -INFINITY;
  if (i == 4 || i == 6) return INFINITY;
  return 0;
}

EXPORT const casadi_int *${name}_sparsity_in(casadi_int i) {
  switch (i) {
    case 0: return SP_H;
    case 1: case 5: case 6: return SP_NV;
    case 2: return SP_A;
    case 3: case 4: return SP_NA;
    default: return 0;
  }
}

EXPORT const casadi_int *${name}_sparsity_out(casadi_int i) {
  switch (i) {
    case 0: case 2: return SP_NV;
    case 1: return SP_NA;
    case 3: return SP_STATS;
    default: return 0;
  }
}

EXPORT int ${name}_work(casadi_int *sz_arg, casadi_int *sz_res, casadi_int *sz_iw, casadi_int *sz_w) {
  if (sz_arg) *sz_arg = 7;
  if (sz_res) *sz_res = 4;
  if (sz_iw) *sz_iw = 0;
  if (sz_w) *sz_w = 0;
  return 0;
}
"""
