"""C kernels for the networks on the CPU: a row kernel for the hidden layers, batched products, an FMA loop.

A hidden layer, after its bias-free matmul, is a chain of row-wise operations that torch runs as
separate kernels, each one a pass over the whole activation: the bias, the dropout mask, the
normalization and the per-member affine (LayerNorm members), ReLU; and in a LayerNorm member's
backward pass ReLU's threshold, the affine's gradients (column sums), the affine's scale,
LayerNorm's backward, the 1/σ, the mask and the bias gradient (another column sum). With a
256-wide row held in L1 cache, one C loop does the forward chain per row and two the backward
one (one for a layer without LayerNorm). The actor's tanh-Gaussian sample and its backward pass
are one loop each over the head's output; SAC's losses are one pass each; a sparse dropout mask
is written from its dropped units' gaps in one pass (`sparse_mask`).

Arguments cross into C packed as one array of longs (`_ARGS`): ctypes converts one argument
instead of up to sixteen.

The products (`bmm`): on x86 with AVX2 and FMA, the wide batched products of `mlp_kernel` (output
widths that are multiples of 16) can run in a register-tiled kernel that reads transposed
operands through their strides, and the narrow ones (at most 8 output columns: the heads, d/da)
in a kernel of per-row dot products. `gemm_choice` says whether they do by default (`AVTD_GEMM`: on
AMD CPUs, where MKL runs its generic code path). `fma_peak` is the loop `bench flops` times for
the cores' fused multiply-add limit.

The source below is compiled on first use with the system C compiler (`$CC`, else `gcc`) and
OpenMP, into a cache keyed by the source, the flags and the CPU's features, and loaded with
ctypes (which releases the GIL for the call). The OpenMP runtime is the one torch already loaded
(both are libgomp.so.1), and each call uses torch's thread count, so the learner's thread budget
holds. Without a compiler, on other dtypes or devices, under torch.compile, with
`AVTD_NATIVE=0`, or inside `disabled()`, `mlp_kernel` runs its torch operations instead: the same
arithmetic (the tests hold the two to 1e-5), summed in a different order.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import logging
import os
import shutil
import struct
import subprocess
import tempfile
import threading
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import torch

from avtd_dist import runtime

log = logging.getLogger(__name__)

SOURCE = r"""
#include <math.h>
#include <omp.h>
#include <string.h>

/* x <- (x + bias) * mask over one row; either may be NULL. */
static inline void bias_mask(float *x, const float *bias, const float *mk, long H) {
    if (bias && mk) {
        #pragma omp simd
        for (long j = 0; j < H; j++) x[j] = (x[j] + bias[j]) * mk[j];
    } else if (bias) {
        #pragma omp simd
        for (long j = 0; j < H; j++) x[j] += bias[j];
    } else if (mk) {
        #pragma omp simd
        for (long j = 0; j < H; j++) x[j] *= mk[j];
    }
}

/* A layer without LayerNorm, in place: h [m, B, H] <- relu((h + bias) * mask); bias [m, H] or
   NULL, mask [m, B, H] or NULL. */
void bias_mask_relu(float *h, const float *bias, const float *mask, long m, long B, long H, int threads) {
    long rows = m * B;
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (long r = 0; r < rows; r++) {
        float *x = h + r * H;
        bias_mask(x, bias ? bias + (r / B) * H : NULL, mask ? mask + r * H : NULL, H);
        #pragma omp simd
        for (long j = 0; j < H; j++) x[j] = x[j] > 0.f ? x[j] : 0.f;
    }
}

/* Row reductions in four 8-lane partial sums (one chain of vector adds waits on the add's latency
   at every step: a LayerNorm row took 1.36x as long with it), added in a fixed order, so a row
   gives the same bits wherever it is. H need not be a multiple of 32: the rest goes 8 wide into
   the first partial sum, then one by one after the 8-lane sum. */
typedef float v8r __attribute__((vector_size(32), aligned(4), may_alias));
static inline float hsum8(v8r v) { return ((v[0] + v[1]) + (v[2] + v[3])) + ((v[4] + v[5]) + (v[6] + v[7])); }

/* x <- (x + bias) * mask over one row (`bias_mask`), returning the sum of the new x. */
static inline __attribute__((always_inline)) float bias_mask_sum_k(float *x, const float *bias, const float *mk,
                                                                   long H, const int hb, const int hm) {
    v8r a[4] = {{0}, {0}, {0}, {0}};
    long j = 0;
    for (; j + 32 <= H; j += 32)
        for (int q = 0; q < 4; q++) {
            v8r v = *(v8r *)(x + j + 8 * q);
            if (hb) v += *(const v8r *)(bias + j + 8 * q);
            if (hm) v *= *(const v8r *)(mk + j + 8 * q);
            *(v8r *)(x + j + 8 * q) = v;
            a[q] += v;
        }
    for (; j + 8 <= H; j += 8) {
        v8r v = *(v8r *)(x + j);
        if (hb) v += *(const v8r *)(bias + j);
        if (hm) v *= *(const v8r *)(mk + j);
        *(v8r *)(x + j) = v;
        a[0] += v;
    }
    float s = hsum8((a[0] + a[1]) + (a[2] + a[3]));
    for (; j < H; j++) {
        float v = x[j];
        if (hb) v += bias[j];
        if (hm) v *= mk[j];
        x[j] = v;
        s += v;
    }
    return s;
}
static inline float bias_mask_sum(float *x, const float *bias, const float *mk, long H) {
    if (bias && mk) return bias_mask_sum_k(x, bias, mk, H, 1, 1);
    if (bias) return bias_mask_sum_k(x, bias, mk, H, 1, 0);
    if (mk) return bias_mask_sum_k(x, bias, mk, H, 0, 1);
    return bias_mask_sum_k(x, bias, mk, H, 0, 0);
}

/* The sum of (x[j] - c)^2 over one row. */
static inline float centered_squares(const float *x, float c, long H) {
    v8r a[4] = {{0}, {0}, {0}, {0}};
    long j = 0;
    for (; j + 32 <= H; j += 32)
        for (int q = 0; q < 4; q++) {
            v8r d = *(const v8r *)(x + j + 8 * q) - c;
            a[q] += d * d;
        }
    for (; j + 8 <= H; j += 8) {
        v8r d = *(const v8r *)(x + j) - c;
        a[0] += d * d;
    }
    float s = hsum8((a[0] + a[1]) + (a[2] + a[3]));
    for (; j < H; j++) { float d = x[j] - c; s += d * d; }
    return s;
}

/* One LayerNorm run's layer, in place: h [m, B, H] <- relu(n * scale + shift) with
   n = (x - mean) / sqrt(var + eps) and x = (h + bias) * mask (bias [m, H], mask [m, B, H], each
   or NULL); scale and shift [m, H]; saves n [m, B, H] and 1/sqrt(var + eps) [m, B] for the
   backward pass. */
void ln_relu_forward(float *h, const float *bias, const float *mask, const float *scale, const float *shift,
                     float *n_out, float *rstd_out, long m, long B, long H, float eps, int threads) {
    long rows = m * B;
    #pragma omp parallel for num_threads(threads) schedule(static)
    for (long r = 0; r < rows; r++) {
        float *x = h + r * H, *n = n_out + r * H;
        const float *sc = scale + (r / B) * H, *sh = shift + (r / B) * H;
        float mean = bias_mask_sum(x, bias ? bias + (r / B) * H : NULL, mask ? mask + r * H : NULL, H) / (float)H;
        float v = centered_squares(x, mean, H);
        float rs = 1.f / sqrtf(v / (float)H + eps);
        rstd_out[r] = rs;
        #pragma omp simd
        for (long j = 0; j < H; j++) {
            float y = (x[j] - mean) * rs;
            n[j] = y;
            y = y * sc[j] + sh[j];
            x[j] = y > 0.f ? y : 0.f;
        }
    }
}

/* One row of the backward pass: g (in: dL/d(layer output); out: dL/d(matmul output)). */
static inline void row_backward(float *g, const float *o, const float *n, float rs, const float *sc,
                                const float *mk, float *acc_scale, float *acc_shift, float *acc_bias,
                                long H, const int sums) {
    float s1 = 0.f, s2 = 0.f;
    #pragma omp simd reduction(+:s1, s2)
    for (long j = 0; j < H; j++) {
        float gj = o[j] > 0.f ? g[j] : 0.f;
        if (sums) { acc_scale[j] += gj * n[j]; acc_shift[j] += gj; }
        float d = gj * sc[j];
        g[j] = d;
        s1 += d;
        s2 += d * n[j];
    }
    float a = s1 / (float)H, b = s2 / (float)H;
    if (mk) {
        #pragma omp simd
        for (long j = 0; j < H; j++) {
            float d = (g[j] - a - n[j] * b) * rs * mk[j];
            g[j] = d;
            if (sums) acc_bias[j] += d;
        }
    } else {
        #pragma omp simd
        for (long j = 0; j < H; j++) {
            float d = (g[j] - a - n[j] * b) * rs;
            g[j] = d;
            if (sums) acc_bias[j] += d;
        }
    }
}

/* The backward pass of ln_relu_forward, in place on grad [m, B, H]; `out` is the layer's output.
   With grad_scale, grad_shift and grad_bias ([m, H] each, or all NULL) it also writes the column
   sums that are the affine's and the matmul bias's gradients; scratch holds threads * m * 3 * H
   floats for the per-thread partial sums. */
void ln_relu_backward(float *grad, const float *out, const float *n, const float *rstd,
                      const float *scale, const float *mask, float *grad_scale, float *grad_shift,
                      float *grad_bias, float *scratch, long m, long B, long H, int threads) {
    const int sums = grad_scale != NULL;
    const long per = m * 3 * H;
    #pragma omp parallel num_threads(threads)
    {
        int T = omp_get_num_threads(), t = omp_get_thread_num();
        float *acc = sums ? scratch + t * per : NULL;
        if (sums) memset(acc, 0, sizeof(float) * per);
        long lo = B * t / T, hi = B * (t + 1) / T;
        for (long k = 0; k < m; k++) {
            float *as = sums ? acc + k * 3 * H : NULL, *ah = sums ? as + H : NULL, *ab = sums ? ah + H : NULL;
            for (long b = lo; b < hi; b++) {
                long r = k * B + b;
                const float *mk = mask ? mask + r * H : NULL, *sc = scale + k * H;
                if (sums)
                    row_backward(grad + r * H, out + r * H, n + r * H, rstd[r], sc, mk, as, ah, ab, H, 1);
                else
                    row_backward(grad + r * H, out + r * H, n + r * H, rstd[r], sc, mk, NULL, NULL, NULL, H, 0);
            }
        }
        if (sums) {
            #pragma omp barrier
            #pragma omp for schedule(static)
            for (long i = 0; i < per; i++) {
                float s = 0.f;
                for (int u = 0; u < T; u++) s += scratch[u * per + i];
                long k = i / (3 * H), which = (i / H) % 3, j = i % H;
                float *dst = which == 0 ? grad_scale : which == 1 ? grad_shift : grad_bias;
                dst[k * H + j] = s;
            }
        }
    }
}

/* A layer without LayerNorm, backward, in place on grad [m, B, H]: grad <- (out > 0 ? grad : 0) *
   mask, out being the layer's output and mask [m, B, H] or NULL. With grad_bias ([m, H], or NULL)
   it also writes the column sums, the matmul bias's gradient; scratch holds threads * m * H floats
   for the per-thread partial sums. Each thread takes the same rows of every member, so a member's
   sums do not depend on the group it is in. With gq ([m, B]) and wq ([m, H]) grad is not read but
   written: its incoming value is the outer product gq[b] * wq[j], the gradient a one-output layer
   (a critic's Q head) passes back to its input. */
void relu_backward(float *grad, const float *out, const float *mask, float *grad_bias, float *scratch,
                   const float *gq, const float *wq, long m, long B, long H, int threads) {
    const int sums = grad_bias != NULL;
    const long per = m * H;
    #pragma omp parallel num_threads(threads)
    {
        int T = omp_get_num_threads(), t = omp_get_thread_num();
        float *acc = sums ? scratch + t * per : NULL;
        if (sums) memset(acc, 0, sizeof(float) * per);
        long lo = B * t / T, hi = B * (t + 1) / T;
        for (long k = 0; k < m; k++) {
            float *ab = sums ? acc + k * H : NULL;
            for (long b = lo; b < hi; b++) {
                long r = k * B + b;
                float *g = grad + r * H;
                const float *o = out + r * H, *mk = mask ? mask + r * H : NULL;
                if (gq) {
                    /* The row of the outer product first (in L1): a multiply inside the select
                       below would not be vectorized, as it might raise where the scalar code does not. */
                    const float q = gq[r], *w = wq + k * H;
                    #pragma omp simd
                    for (long j = 0; j < H; j++) g[j] = q * w[j];
                }
                if (mk) {
                    #pragma omp simd
                    for (long j = 0; j < H; j++) g[j] = (o[j] > 0.f ? g[j] : 0.f) * mk[j];
                } else {
                    #pragma omp simd
                    for (long j = 0; j < H; j++) g[j] = o[j] > 0.f ? g[j] : 0.f;
                }
                if (sums) {
                    #pragma omp simd
                    for (long j = 0; j < H; j++) ab[j] += g[j];
                }
            }
        }
        if (sums) {
            #pragma omp barrier
            #pragma omp for schedule(static)
            for (long i = 0; i < per; i++) {
                float s = 0.f;
                for (int u = 0; u < T; u++) s += scratch[u * per + i];
                grad_bias[i] = s;
            }
        }
    }
}

/* Batched matrix products, C[m] = A[m] @ B[m] for m < nb, for x86 with AVX2 and FMA. A [M, K] has
   element (i, k) at A + i*ars + k*acs, B [K, N] element (k, j) at B + k*brs + j*bcs, C [M, N] is
   row-major with row stride ldc; as, bs, cs are the batch strides. N is a multiple of 16. Each
   6x16 tile of C is summed over K in order by one thread (K in blocks of 256, each block's sum
   added to the tile), so a member's result depends neither on the batch size nor on the thread
   count. B's 16-column panel is packed into a contiguous buffer per K block; A is read in place. */
#if defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>
#define GEMM_MR 6
#define GEMM_NR 16
#define GEMM_KC 256

int gemm_available(void) { return 1; }

static void gemm_pack(const float *B, long brs, long bcs, long k0, long kc, long j0, float *bp) {
    if (bcs == 1) {
        for (long k = 0; k < kc; k++) memcpy(bp + k * GEMM_NR, B + (k0 + k) * brs + j0, GEMM_NR * sizeof(float));
    } else {
        for (long k = 0; k < kc; k++) {
            const float *src = B + (k0 + k) * brs + j0 * bcs;
            for (int j = 0; j < GEMM_NR; j++) bp[k * GEMM_NR + j] = src[j * bcs];
        }
    }
}

/* What a product's store does to each member's result (the row work of a layer without LayerNorm,
   fused into the product): GEMM_PLAIN stores C; GEMM_RELU stores relu((C + bias) * mask), the
   forward pass (`bias_mask_relu`); GEMM_RELU_BACKWARD stores (out > 0 ? C : 0) * mask and adds
   the stored values' column sums into `sums`, the backward pass (`relu_backward`). bias is the
   member's [N] (or NULL); out and mask its [M, N] with row stride ldc (mask may be NULL); sums its
   [N] (or NULL). */
#define GEMM_PLAIN 0
#define GEMM_RELU 1
#define GEMM_RELU_BACKWARD 2
typedef struct { int kind; const float *bias, *out, *mask; float *sums; } gemm_epilogue;

/* One row of a tile, v0 and v1 its 16 values: added to C's partial sum (`add`), through the
   epilogue `ep` (or NULL: stored plain), into row r of the tile at c. */
static inline __attribute__((always_inline)) void gemm_store_row(float *c, long ldc, int r, __m256 v0, __m256 v1,
                                                                 int add, const gemm_epilogue *ep, __m256 *sum) {
    float *cr = c + r * ldc;
    const __m256 zero = _mm256_setzero_ps();
    if (add) {
        v0 = _mm256_add_ps(_mm256_loadu_ps(cr), v0);
        v1 = _mm256_add_ps(_mm256_loadu_ps(cr + 8), v1);
    }
    if (ep && ep->kind == GEMM_RELU) {
        if (ep->bias) {
            v0 = _mm256_add_ps(v0, _mm256_loadu_ps(ep->bias));
            v1 = _mm256_add_ps(v1, _mm256_loadu_ps(ep->bias + 8));
        }
        if (ep->mask) {
            v0 = _mm256_mul_ps(v0, _mm256_loadu_ps(ep->mask + r * ldc));
            v1 = _mm256_mul_ps(v1, _mm256_loadu_ps(ep->mask + r * ldc + 8));
        }
        v0 = _mm256_max_ps(v0, zero);  /* max(x, 0) with 0 second: 0 for NaN and -0, as x > 0 ? x : 0. */
        v1 = _mm256_max_ps(v1, zero);
    } else if (ep && ep->kind == GEMM_RELU_BACKWARD) {
        const float *orow = ep->out + r * ldc;
        v0 = _mm256_and_ps(v0, _mm256_cmp_ps(_mm256_loadu_ps(orow), zero, _CMP_GT_OQ));
        v1 = _mm256_and_ps(v1, _mm256_cmp_ps(_mm256_loadu_ps(orow + 8), zero, _CMP_GT_OQ));
        if (ep->mask) {
            v0 = _mm256_mul_ps(v0, _mm256_loadu_ps(ep->mask + r * ldc));
            v1 = _mm256_mul_ps(v1, _mm256_loadu_ps(ep->mask + r * ldc + 8));
        }
        sum[0] = _mm256_add_ps(sum[0], v0);
        sum[1] = _mm256_add_ps(sum[1], v1);
    }
    _mm256_storeu_ps(cr, v0);
    _mm256_storeu_ps(cr + 8, v1);
}

/* One tile of `rows` <= 6 rows (rows past it repeat the last one and are not stored); `add` adds
   to C's stored partial sum (a later K block), `ep` (at the last K block, else NULL) is the
   member's epilogue at this tile (its pointers at the tile's first element), `sum` the column sums
   of the tile's 16 columns that GEMM_RELU_BACKWARD accumulates, rows in order. The rows are
   stored one by one from named registers (an array indexed by the row would go through memory). */
static inline __attribute__((always_inline)) void gemm_tile(const float *const *ap, long acs, const float *bp,
                                                            long kc, float *c, long ldc, int rows, int add,
                                                            const gemm_epilogue *ep, __m256 *sum) {
    const float *a0p = ap[0], *a1p = ap[1], *a2p = ap[2], *a3p = ap[3], *a4p = ap[4], *a5p = ap[5];
    __m256 c00 = _mm256_setzero_ps(), c01 = c00, c10 = c00, c11 = c00, c20 = c00, c21 = c00,
           c30 = c00, c31 = c00, c40 = c00, c41 = c00, c50 = c00, c51 = c00;
    for (long k = 0; k < kc; k++) {
        __m256 b0 = _mm256_load_ps(bp + k * GEMM_NR), b1 = _mm256_load_ps(bp + k * GEMM_NR + 8), a;
        long o = k * acs;
        a = _mm256_broadcast_ss(a0p + o); c00 = _mm256_fmadd_ps(a, b0, c00); c01 = _mm256_fmadd_ps(a, b1, c01);
        a = _mm256_broadcast_ss(a1p + o); c10 = _mm256_fmadd_ps(a, b0, c10); c11 = _mm256_fmadd_ps(a, b1, c11);
        a = _mm256_broadcast_ss(a2p + o); c20 = _mm256_fmadd_ps(a, b0, c20); c21 = _mm256_fmadd_ps(a, b1, c21);
        a = _mm256_broadcast_ss(a3p + o); c30 = _mm256_fmadd_ps(a, b0, c30); c31 = _mm256_fmadd_ps(a, b1, c31);
        a = _mm256_broadcast_ss(a4p + o); c40 = _mm256_fmadd_ps(a, b0, c40); c41 = _mm256_fmadd_ps(a, b1, c41);
        a = _mm256_broadcast_ss(a5p + o); c50 = _mm256_fmadd_ps(a, b0, c50); c51 = _mm256_fmadd_ps(a, b1, c51);
    }
    gemm_store_row(c, ldc, 0, c00, c01, add, ep, sum);
    if (rows > 1) gemm_store_row(c, ldc, 1, c10, c11, add, ep, sum);
    if (rows > 2) gemm_store_row(c, ldc, 2, c20, c21, add, ep, sum);
    if (rows > 3) gemm_store_row(c, ldc, 3, c30, c31, add, ep, sum);
    if (rows > 4) gemm_store_row(c, ldc, 4, c40, c41, add, ep, sum);
    if (rows > 5) gemm_store_row(c, ldc, 5, c50, c51, add, ep, sum);
}

/* Member m's epilogue from `runs` (NULL, or a count then 6 longs per run of members: start, stop,
   kind, bias or out, mask, sums, each pointer at the run's first member, 0 for NULL). */
static gemm_epilogue gemm_member_epilogue(const long *runs, long m, long M, long N) {
    gemm_epilogue e = {GEMM_PLAIN, NULL, NULL, NULL, NULL};
    if (!runs) return e;
    for (long u = 0; u < runs[0]; u++) {
        const long *d = runs + 1 + 6 * u;
        if (m < d[0] || m >= d[1]) continue;
        long i = m - d[0];
        e.kind = (int)d[2];
        if (e.kind == GEMM_RELU) {
            e.bias = d[3] ? (const float *)d[3] + i * N : NULL;
        } else {
            e.out = (const float *)d[3] + i * M * N;
            e.sums = d[5] ? (float *)d[5] + i * N : NULL;
        }
        e.mask = d[4] ? (const float *)d[4] + i * M * N : NULL;
        break;
    }
    return e;
}

void gemm_batched(const float *A, const float *B, float *C, long nb, long M, long K, long N,
                  long as, long ars, long acs, long bs, long brs, long bcs, long cs, long ldc, int threads,
                  const long *runs) {
    long panels = N / GEMM_NR, tasks = nb * panels;
    #pragma omp parallel num_threads(threads)
    {
        float bp[GEMM_KC * GEMM_NR] __attribute__((aligned(64)));
        const float *ap[GEMM_MR];
        #pragma omp for schedule(static)
        for (long t = 0; t < tasks; t++) {
            long m = t / panels, j0 = (t % panels) * GEMM_NR;
            const float *Am = A + m * as, *Bm = B + m * bs;
            float *Cm = C + m * cs;
            gemm_epilogue e = gemm_member_epilogue(runs, m, M, ldc);
            __m256 sum[2] = {_mm256_setzero_ps(), _mm256_setzero_ps()};
            /* K = 0 runs one empty block: the epilogue applies to a zero product. */
            for (long k0 = 0; k0 < K || k0 == 0; k0 += GEMM_KC) {
                long kc = K - k0 < GEMM_KC ? K - k0 : GEMM_KC;
                int last = k0 + kc >= K;
                gemm_pack(Bm, brs, bcs, k0, kc, j0, bp);
                for (long i0 = 0; i0 < M; i0 += GEMM_MR) {
                    int rows = M - i0 < GEMM_MR ? (int)(M - i0) : GEMM_MR;
                    for (int r = 0; r < GEMM_MR; r++) ap[r] = Am + (i0 + (r < rows ? r : rows - 1)) * ars + k0 * acs;
                    gemm_epilogue te = e;  /* At this tile. */
                    if (te.bias) te.bias += j0;
                    if (te.out) te.out += i0 * ldc + j0;
                    if (te.mask) te.mask += i0 * ldc + j0;
                    gemm_tile(ap, acs, bp, kc, Cm + i0 * ldc + j0, ldc, rows, k0 > 0,
                              last && e.kind != GEMM_PLAIN ? &te : NULL, sum);
                }
            }
            if (e.kind == GEMM_RELU_BACKWARD && e.sums) {
                _mm256_storeu_ps(e.sums + j0, sum[0]);
                _mm256_storeu_ps(e.sums + j0 + 8, sum[1]);
            }
        }
    }
}

/* Narrow products, C[m] = A[m] @ B[m] (+ bias[m]) for N <= 8 output columns: the heads (Q, N = 1;
   the actor's mean and log std) and d/da. A's rows are contiguous (A[m][i][k] at A + m*as + i*ars
   + k), B[m][k][j] is at B + m*bs + k*brs + j*bcs, bias[m][j] at bias + m*bias_s + j (or NULL), C
   is contiguous [nb, M, N]. B's N columns of each member are first packed into `packed` [nb, N, K]
   as contiguous rows; then each task takes R rows of one member's A, R·N <= 8 sums of 8-wide
   FMAs held in registers (R and N known to the compiler in each case). Each output is one
   thread's sum in a fixed order, so it depends neither on the batch nor on the thread count. */
typedef float v8 __attribute__((vector_size(32)));
typedef float v8u __attribute__((vector_size(32), aligned(4)));

static inline __attribute__((always_inline)) void narrow_tile(const float *const *a, const float *bt, long K,
                                                             const float *bias, float *c, int rows, int R, int N) {
    v8 acc[4][8];
    for (int r = 0; r < R; r++)
        for (int j = 0; j < N; j++) acc[r][j] = (v8){0.f, 0.f, 0.f, 0.f, 0.f, 0.f, 0.f, 0.f};
    long k = 0;
    for (; k + 8 <= K; k += 8) {
        v8 x[4];
        for (int r = 0; r < R; r++) x[r] = *(const v8u *)(a[r] + k);
        for (int j = 0; j < N; j++) {
            v8 w = *(const v8u *)(bt + j * K + k);
            for (int r = 0; r < R; r++) acc[r][j] += x[r] * w;
        }
    }
    for (int r = 0; r < rows; r++)
        for (int j = 0; j < N; j++) {
            v8 v = acc[r][j];
            float s = ((v[0] + v[1]) + (v[2] + v[3])) + ((v[4] + v[5]) + (v[6] + v[7]));
            for (long t = k; t < K; t++) s += a[r][t] * bt[j * K + t];
            c[r * N + j] = bias ? s + bias[j] : s;
        }
}

static void narrow_rows(const float *const *a, const float *bt, long K, const float *bias, float *c, int rows,
                        long N) {
    switch (N) {  /* R·N <= 8 accumulators, R <= 4. */
        case 1: narrow_tile(a, bt, K, bias, c, rows, 4, 1); break;
        case 2: narrow_tile(a, bt, K, bias, c, rows, 4, 2); break;
        case 3: narrow_tile(a, bt, K, bias, c, rows, 2, 3); break;
        case 4: narrow_tile(a, bt, K, bias, c, rows, 2, 4); break;
        case 5: narrow_tile(a, bt, K, bias, c, rows, 1, 5); break;
        case 6: narrow_tile(a, bt, K, bias, c, rows, 1, 6); break;
        case 7: narrow_tile(a, bt, K, bias, c, rows, 1, 7); break;
        default: narrow_tile(a, bt, K, bias, c, rows, 1, 8); break;
    }
}

void gemm_narrow(const float *A, const float *B, const float *bias, float *C, float *packed, long nb, long M,
                 long K, long N, long as, long ars, long bs, long brs, long bcs, long bias_s, int threads) {
    const long R = N == 1 || N == 2 ? 4 : N <= 4 ? 2 : 1, tiles = (M + R - 1) / R;
    #pragma omp parallel num_threads(threads)
    {
        const float *ap[4];
        /* packed [nb, N, K]: member m's columns of B as contiguous rows. */
        #pragma omp for schedule(static)
        for (long mj = 0; mj < nb * N; mj++) {
            long m = mj / N, j = mj % N;
            const float *Bm = B + m * bs;
            for (long k = 0; k < K; k++) packed[mj * K + k] = Bm[k * brs + j * bcs];
        }
        #pragma omp for schedule(static)
        for (long t = 0; t < nb * tiles; t++) {
            long m = t / tiles, i0 = (t % tiles) * R;
            const float *Am = A + m * as, *bm = bias ? bias + m * bias_s : NULL;
            int rows = M - i0 < R ? (int)(M - i0) : (int)R;
            for (int r = 0; r < R; r++) ap[r] = Am + (i0 + (r < rows ? r : rows - 1)) * ars;
            narrow_rows(ap, packed + m * N * K, K, bm, C + (m * M + i0) * N, rows, N);
        }
    }
}
#else
int gemm_available(void) { return 0; }

void gemm_narrow(const float *A, const float *B, const float *bias, float *C, float *packed, long nb, long M,
                 long K, long N, long as, long ars, long bs, long brs, long bcs, long bias_s, int threads) {
    (void)A; (void)B; (void)bias; (void)C; (void)packed; (void)nb; (void)M; (void)K; (void)N; (void)as;
    (void)ars; (void)bs; (void)brs; (void)bcs; (void)bias_s; (void)threads;
}

void gemm_batched(const float *A, const float *B, float *C, long nb, long M, long K, long N,
                  long as, long ars, long acs, long bs, long brs, long bcs, long cs, long ldc, int threads,
                  const long *runs) {
    (void)A; (void)B; (void)C; (void)nb; (void)M; (void)K; (void)N; (void)as; (void)ars; (void)acs;
    (void)bs; (void)brs; (void)bcs; (void)cs; (void)ldc; (void)threads; (void)runs;
}
#endif

/* The tanh-Gaussian policy's sample (SAC, Haarnoja et al. 2018, eq. 21) from the actor head's
   output. head is [M, B, 2A], element (m, b, c) at head + m*hm + b*hb + c*hc: μ in columns
   [0, A), log σ before its clip to [lo, hi] in [A, 2A); noise ε and a are contiguous [M, B, A],
   logp [M, B]. u = μ + σε, a = tanh u, log π = Σ_j −ε²/2 − log σ − log(2π)/2 − 2(log 2 − u −
   softplus(−2u)), softplus(x) = x above 20 as torch's. One thread: M·B·A is a few thousand values. */
static inline float clip(float x, float lo, float hi) { return x < lo ? lo : x > hi ? hi : x; }

void tanh_gaussian_fwd(const float *head, long hm, long hb, long hc, const float *noise, float *a, float *logp,
                       long M, long B, long A, float lo, float hi) {
    const float half_log_2pi = 0.91893853320467274f, log_2 = 0.69314718055994531f;
    for (long m = 0; m < M; m++)
        for (long b = 0; b < B; b++) {
            const float *h = head + m * hm + b * hb, *e = noise + (m * B + b) * A;
            float *ar = a + (m * B + b) * A, s = 0.f;
            for (long j = 0; j < A; j++) {
                float ls = clip(h[(A + j) * hc], lo, hi);
                float u = h[j * hc] + expf(ls) * e[j], x = -2.f * u;
                float sp = x > 20.f ? x : log1pf(expf(x));
                ar[j] = tanhf(u);
                s += (-0.5f * e[j] * e[j] - ls - half_log_2pi) - 2.f * (log_2 - u - sp);
            }
            logp[m * B + b] = s;
        }
}

/* Its backward pass: from dL/da [M, B, A] (contiguous) and dL/d log π (element (m, b) at
   gl + m*gm + b*gb), dL/dhead into grad_head [M, B, 2A] (contiguous): dμ = du = da·(1 − a²) +
   2·dlogπ·a, d log σ = (du·σ·ε − dlogπ) where lo ≤ log σ ≤ hi before the clip, else 0. */
void tanh_gaussian_bwd(const float *head, long hm, long hb, long hc, const float *noise, const float *a,
                       const float *ga, const float *gl, long gm, long gb, float *grad_head,
                       long M, long B, long A, float lo, float hi) {
    for (long m = 0; m < M; m++)
        for (long b = 0; b < B; b++) {
            const float *h = head + m * hm + b * hb;
            long r = (m * B + b) * A;
            float g = gl[m * gm + b * gb], *out = grad_head + 2 * r;
            for (long j = 0; j < A; j++) {
                float raw = h[(A + j) * hc], aj = a[r + j];
                float du = ga[r + j] * (1.f - aj * aj) + 2.f * g * aj;
                out[j] = du;
                out[A + j] = (raw >= lo && raw <= hi) ? du * expf(raw) * noise[r + j] - g : 0.f;
            }
        }
}

/* SAC's losses for K agents with J critics each over a batch of B (`losses`' formulas, one pass
   each): q [K, J, B], y, logp, reward, terminated [K, B], log_alpha [K], all contiguous; the
   temperature is alpha_k = exp(log_alpha[k]). Means are summed in double, in order. */

/* The critic target y = r + gamma * (1 - terminated) * (min_j nq_j - alpha * nlogp) (nlogp NULL:
   the deterministic backup, no entropy term). */
void sac_target(const float *r, const float *d, const float *nq, const float *nlogp, const float *log_alpha,
                float gamma, float *y, long K, long J, long B) {
    for (long k = 0; k < K; k++) {
        const float alpha = expf(log_alpha[k]);
        for (long b = 0; b < B; b++) {
            long i = k * B + b;
            float v = nq[k * J * B + b];
            for (long j = 1; j < J; j++) { float x = nq[(k * J + j) * B + b]; v = x < v ? x : v; }
            if (nlogp) v = v - alpha * nlogp[i];
            y[i] = r[i] + gamma * (1.f - d[i]) * v;
        }
    }
}

/* dJ_Q/dq = 2 (q - y) / B into grad [K, J, B]; info [K, 3]: the loss sum_j mean_b (q - y)^2, the
   TD error (its mean over the critics) and the mean Q. */
void sac_critic_grad(const float *q, const float *y, float *grad, float *info, long K, long J, long B) {
    const float scale = 2.f / (float)B;
    for (long k = 0; k < K; k++) {
        double loss = 0.0, qsum = 0.0;
        for (long j = 0; j < J; j++) {
            const float *qj = q + (k * J + j) * B, *yk = y + k * B;
            float *gj = grad + (k * J + j) * B;
            double sq = 0.0;
            for (long b = 0; b < B; b++) {
                float diff = qj[b] - yk[b];
                sq += (double)diff * diff;
                qsum += qj[b];
                gj[b] = diff * scale;
            }
            loss += sq / (double)B;
        }
        info[3 * k] = (float)loss;
        info[3 * k + 1] = (float)(loss / (double)J);
        info[3 * k + 2] = (float)(qsum / (double)(J * B));
    }
}

/* J_pi = mean_b (alpha logp - min_j q_j): dJ/dq = -1/B on the smallest critic (the first of equal
   ones, as torch.min), 0 elsewhere, into grad_q [K, J, B]; dJ/dlogp = alpha / B into grad_logp
   [K, B]; info [K, 2]: the loss and the entropy -mean_b logp. */
void sac_actor_grad(const float *q, const float *logp, const float *log_alpha, float *grad_q, float *grad_logp,
                    float *info, long K, long J, long B) {
    const float inv = 1.f / (float)B;
    for (long k = 0; k < K; k++) {
        const float alpha = expf(log_alpha[k]), ga = alpha / (float)B;
        double loss = 0.0, lsum = 0.0;
        for (long b = 0; b < B; b++) {
            long low = 0;
            float v = q[k * J * B + b];
            for (long j = 1; j < J; j++) {
                float x = q[(k * J + j) * B + b];
                if (x < v) { v = x; low = j; }
            }
            for (long j = 0; j < J; j++) grad_q[(k * J + j) * B + b] = j == low ? -inv : 0.f;
            float lp = logp[k * B + b];
            grad_logp[k * B + b] = ga;
            loss += (double)(alpha * lp - v);
            lsum += lp;
        }
        info[2 * k] = (float)(loss / (double)B);
        info[2 * k + 1] = (float)(-lsum / (double)B);
    }
}

/* A dropout mask drawn as the gaps of a Bernoulli(rate) process (`networks.drop_positions`): with
   from = start, each of the `count` gaps g (whole numbers >= 0, as float64) drops unit
   from + g, then from = that unit + 1. start == 0 first sets all n units to `keep`. Drops are set
   to +0 until one would fall at or past n: then -1 is returned; otherwise every gap was used and
   the next start (from) is returned. A gap that is negative or NaN returns -2, writing no drop. */
long sparse_mask(float *mask, long n, const double *gaps, long count, long start, float keep) {
    if (start == 0)
        for (long j = 0; j < n; j++) mask[j] = keep;
    long from = start;
    for (long i = 0; i < count; i++) {
        double g = gaps[i];
        if (!(g >= 0.0)) return -2;
        if (g >= (double)(n - from)) return -1;  /* Compared in double: a huge gap cannot overflow. */
        long drop = from + (long)g;
        mask[drop] = 0.f;
        from = drop + 1;
    }
    return from;
}

/* The entry points above with their arguments in one array of longs (pointers as addresses, 0 for
   NULL): one argument for ctypes to convert instead of up to sixteen. */
#define P(i) ((float *)a[i])
void bias_mask_relu_v(const long *a) { bias_mask_relu(P(0), P(1), P(2), a[3], a[4], a[5], (int)a[6]); }
void ln_relu_forward_v(const long *a, float eps) {
    ln_relu_forward(P(0), P(1), P(2), P(3), P(4), P(5), P(6), a[7], a[8], a[9], eps, (int)a[10]);
}
void ln_relu_backward_v(const long *a) {
    ln_relu_backward(P(0), P(1), P(2), P(3), P(4), P(5), P(6), P(7), P(8), P(9), a[10], a[11], a[12], (int)a[13]);
}
void gemm_batched_v(const long *a) {  /* a[16]: the epilogue's run count, its runs after it. */
    gemm_batched(P(0), P(1), P(2), a[3], a[4], a[5], a[6], a[7], a[8], a[9], a[10], a[11], a[12], a[13], a[14],
                 (int)a[15], a[16] ? a + 16 : NULL);
}
void gemm_narrow_v(const long *a) {
    gemm_narrow(P(0), P(1), P(2), P(3), P(4), a[5], a[6], a[7], a[8], a[9], a[10], a[11], a[12], a[13], a[14],
                (int)a[15]);
}
void relu_backward_v(const long *a) {
    relu_backward(P(0), P(1), P(2), P(3), P(4), P(5), P(6), a[7], a[8], a[9], (int)a[10]);
}
void tanh_gaussian_fwd_v(const long *a, float lo, float hi) {
    tanh_gaussian_fwd(P(0), a[1], a[2], a[3], P(4), P(5), P(6), a[7], a[8], a[9], lo, hi);
}
void tanh_gaussian_bwd_v(const long *a, float lo, float hi) {
    tanh_gaussian_bwd(P(0), a[1], a[2], a[3], P(4), P(5), P(6), P(7), a[8], a[9], P(10), a[11], a[12], a[13], lo, hi);
}
void sac_target_v(const long *a, float gamma) {
    sac_target(P(0), P(1), P(2), P(3), P(4), gamma, P(5), a[6], a[7], a[8]);
}
void sac_critic_grad_v(const long *a) { sac_critic_grad(P(0), P(1), P(2), P(3), a[4], a[5], a[6]); }
void sac_actor_grad_v(const long *a) { sac_actor_grad(P(0), P(1), P(2), P(3), P(4), P(5), a[6], a[7], a[8]); }
long sparse_mask_v(const long *a, float keep) {
    return sparse_mask(P(0), a[1], (const double *)a[2], a[3], a[4], keep);
}
#undef P

/* The FMA peak: each of `threads` threads runs 12 independent chains a <- a*b + c of the widest
   vectors this build targets (VW floats) for `rounds` rounds, 2 FLOPs per lane. Writes the sum of
   the chains to *sum (so that none is optimized away) and returns the threads the region really
   had; fma_width() is VW. */
#if defined(__AVX512F__)
#define VW 16
#elif defined(__AVX__)
#define VW 8
#else
#define VW 4
#endif
typedef float vf __attribute__((vector_size(VW * sizeof(float))));

int fma_width(void) { return VW; }

int fma_peak(long rounds, int threads, float b_in, float c_in, float *sum) {
    float total = 0.f;
    int started = 0;
    #pragma omp parallel num_threads(threads) reduction(+:total)
    {
        #pragma omp single
        started = omp_get_num_threads();
        vf b = (vf){0} + b_in, c = (vf){0} + c_in;
        vf a0 = b * 0.f, a1 = a0 + 1.f, a2 = a0 + 2.f, a3 = a0 + 3.f, a4 = a0 + 4.f, a5 = a0 + 5.f,
           a6 = a0 + 6.f, a7 = a0 + 7.f, a8 = a0 + 8.f, a9 = a0 + 9.f, a10 = a0 + 10.f, a11 = a0 + 11.f;
        for (long k = 0; k < rounds; k++) {
            a0 = a0 * b + c; a1 = a1 * b + c; a2 = a2 * b + c; a3 = a3 * b + c;
            a4 = a4 * b + c; a5 = a5 * b + c; a6 = a6 * b + c; a7 = a7 * b + c;
            a8 = a8 * b + c; a9 = a9 * b + c; a10 = a10 * b + c; a11 = a11 * b + c;
#if defined(__x86_64__)
            /* The chains stay in registers, each one a dependent FMA per round. */
            __asm__ volatile("" : "+x"(a0), "+x"(a1), "+x"(a2), "+x"(a3), "+x"(a4), "+x"(a5),
                             "+x"(a6), "+x"(a7), "+x"(a8), "+x"(a9), "+x"(a10), "+x"(a11));
#endif
        }
        vf s = ((a0 + a1) + (a2 + a3)) + ((a4 + a5) + (a6 + a7)) + ((a8 + a9) + (a10 + a11));
        for (int j = 0; j < VW; j++) total += s[j];
    }
    *sum = total;
    return started;
}
"""

# -mprefer-vector-width=256: GCC's tuning for some CPUs (znver1) vectorizes loops 128 bits wide;
# the row passes stream memory and run faster 256 wide where AVX2 is there (and no wider elsewhere).
FLAGS = ("-O3", "-march=native", "-mprefer-vector-width=256", "-fopenmp", "-shared", "-fPIC")

_lock = threading.Lock()
_lib: ctypes.CDLL | None = None
_load_error: str | None = None
_disabled_depth = 0


def _cpuinfo_line(*prefixes: str) -> str:
    """The first /proc/cpuinfo line that starts with one of `prefixes`, or "" (no such file or line)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(prefixes):
                return line
    except OSError:
        pass
    return ""


def _cpu_features() -> str:
    return _cpuinfo_line("flags", "Features")


def cache_dir() -> Path:
    """Where the compiled kernel is kept: $AVTD_NATIVE_CACHE, else $XDG_CACHE_HOME/avtd_dist."""
    if os.environ.get("AVTD_NATIVE_CACHE"):
        return Path(os.environ["AVTD_NATIVE_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "avtd_dist"


def _build() -> ctypes.CDLL:
    cc = shutil.which(os.environ.get("CC", "gcc"))
    if cc is None:
        raise RuntimeError(f"no C compiler ({os.environ.get('CC', 'gcc')!r} is not on PATH)")
    key = hashlib.sha256("\0".join([SOURCE, cc, *FLAGS, _cpu_features()]).encode()).hexdigest()[:16]
    target = cache_dir() / f"rowkernel-{key}.so"
    if not target.exists():
        target.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
            src = Path(tmp) / "rowkernel.c"
            src.write_text(SOURCE)
            built = Path(tmp) / target.name
            done = subprocess.run([cc, *FLAGS, str(src), "-o", str(built), "-lm"], capture_output=True,
                                  text=True, timeout=120, check=False)
            if done.returncode != 0:
                raise RuntimeError(f"{cc} failed: {done.stderr.strip()[-500:]}")
            os.replace(built, target)  # Atomic: processes building at once each install a whole file.
    lib = ctypes.CDLL(str(target))
    i64 = ctypes.c_long
    lib.fma_width.argtypes, lib.fma_width.restype = [], ctypes.c_int
    lib.gemm_available.argtypes, lib.gemm_available.restype = [], ctypes.c_int
    args = ctypes.c_char_p  # A `_ARGS` bytes object: the array of longs.
    for name in ("bias_mask_relu_v", "ln_relu_backward_v", "relu_backward_v", "gemm_batched_v", "gemm_narrow_v",
                 "sac_critic_grad_v", "sac_actor_grad_v"):
        getattr(lib, name).argtypes, getattr(lib, name).restype = [args], None
    for name in ("ln_relu_forward_v", "sac_target_v"):
        getattr(lib, name).argtypes, getattr(lib, name).restype = [args, ctypes.c_float], None
    for name in ("tanh_gaussian_fwd_v", "tanh_gaussian_bwd_v"):
        getattr(lib, name).argtypes, getattr(lib, name).restype = [args, ctypes.c_float, ctypes.c_float], None
    lib.sparse_mask_v.argtypes = [args, ctypes.c_float]
    lib.sparse_mask_v.restype = i64
    lib.fma_peak.argtypes = [i64, ctypes.c_int, ctypes.c_float, ctypes.c_float, ctypes.POINTER(ctypes.c_float)]
    lib.fma_peak.restype = ctypes.c_int
    return lib


def library() -> ctypes.CDLL | None:
    """The loaded kernel, building it on first use; None (and one warning) where it cannot be built."""
    global _lib, _load_error
    if _lib is not None or _load_error is not None:
        return _lib
    with _lock:
        if _lib is None and _load_error is None:
            if os.environ.get("AVTD_NATIVE", "1") == "0":
                _load_error = "AVTD_NATIVE=0"
            else:
                try:
                    _lib = _build()
                except (OSError, RuntimeError, subprocess.SubprocessError) as e:
                    _load_error = str(e)
                    log.warning("the C row kernel is unavailable (%s); using torch operations", e)
    return _lib


def unavailable_reason() -> str | None:
    """Why the kernel is not in use, or None when it is."""
    library()
    return _load_error


@contextlib.contextmanager
def disabled() -> Iterator[None]:
    """Within this block mlp_kernel uses torch operations (for A/B benchmarks and tests)."""
    global _disabled_depth
    _disabled_depth += 1
    try:
        yield
    finally:
        _disabled_depth -= 1


_F32 = torch.float32
# The `*_v` entry points' argument arrays, packed as bytes (ctypes passes a bytes object as a
# pointer to its contents, without a copy; packing is several times faster than a ctypes array).
_ARGS = {n: struct.Struct(f"{n}q").pack for n in (5, 7, 9, 10, 11, 14, 16, 17)}


def _args(n: int) -> Callable[..., bytes]:
    """The packer of n longs (the product's, whose length grows with its epilogue's runs, made on first use)."""
    pack = _ARGS.get(n)
    if pack is None:
        pack = _ARGS[n] = struct.Struct(f"{n}q").pack
    return pack


def usable(*tensors: torch.Tensor | None) -> bool:
    """Whether the kernel can run on these (None entries aside): contiguous float32 CPU tensors."""
    # On the update's hot path: plain attribute checks (t.device builds an object per call).
    if _disabled_depth or (_lib is None and library() is None) or torch.compiler.is_compiling():
        return False
    for t in tensors:
        if t is not None and not (t.is_cpu and t.dtype is _F32 and t.is_contiguous()):
            return False
    return True


# ----------------------------------------------------------------- the matrix products
GEMM_NR = 16  # The product kernel's tile width: B's column count must be a multiple of it.
_gemm_override: bool | None = None
Recorded = tuple[str, tuple[int, ...], tuple[int, ...]]  # ("bmm" or "narrow", a's shape, b's shape).
_recorders: list[list[Recorded]] = []


def _vendor() -> str:
    return _cpuinfo_line("vendor_id").partition(":")[2].strip()


@functools.cache
def gemm_choice() -> tuple[bool, str]:
    """Whether the wide products run in the C kernel by default, and why (`AVTD_GEMM`).

    AVTD_GEMM=native or torch picks one; auto (the default) takes the C kernel on AMD CPUs, where
    MKL, the BLAS of torch's x86 builds, runs its generic code path ("Intel(R) Architecture
    processors" in MKL_VERBOSE) rather than its AVX2 one, and torch's products everywhere else.
    Raises ValueError for any other value.
    """
    mode = runtime.gemm_mode()
    if mode == "torch":
        return False, "AVTD_GEMM=torch"
    lib = library()
    if lib is None:
        return False, f"the C kernel is unavailable ({_load_error})"
    if not lib.gemm_available():
        return False, "the C kernel was built without AVX2 and FMA"
    if mode == "native":
        return True, "AVTD_GEMM=native"
    vendor = _vendor()
    if vendor == "AuthenticAMD":
        return True, "an AMD CPU (MKL's generic path)"
    return False, f"a {vendor or 'non-AMD'} CPU (torch's BLAS)"


@contextlib.contextmanager
def gemm_override(on: bool) -> Iterator[None]:
    """Within: the wide products run in the C kernel (on=True, where it was built) or torch's."""
    global _gemm_override
    old, _gemm_override = _gemm_override, on
    try:
        yield
    finally:
        _gemm_override = old


_plain_stores = 0


@contextlib.contextmanager
def plain_stores() -> Iterator[None]:
    """Within: `mlp_kernel`'s products store their results plain and the row passes do the layers'
    row work (`bias_mask_relu`, `relu_backward` after the critic head's outer product), for A/B
    benchmarks and tests of the fused stores (`bmm_relu`, `bmm_relu_backward`, `outer_relu_backward`)."""
    global _plain_stores
    _plain_stores += 1
    try:
        yield
    finally:
        _plain_stores -= 1


def fused_stores() -> bool:
    """Whether `mlp_kernel` fuses the ReLU layers' row work into the passes before it (unless in `plain_stores`)."""
    return not _plain_stores


def gemm_on() -> bool:
    """Whether `mlp_kernel` sends its wide products to `bmm` now: `gemm_override` where one is active
    (so an A/B of the row kernel can keep the products as they were), else off inside `disabled()`,
    else `gemm_choice`."""
    if torch.compiler.is_compiling():
        return False
    if _gemm_override is not None:
        lib = library()
        return _gemm_override and lib is not None and bool(lib.gemm_available())
    if _disabled_depth:
        return False
    return gemm_choice()[0]


def gemm_usable(a: torch.Tensor, b: torch.Tensor, out: torch.Tensor | None = None) -> bool:
    """Whether `bmm` runs a @ b (into out) now: [n, M, K] @ [n, K, N] float32 CPU operands of any
    strides, a contiguous [n, M, N] out, N a multiple of GEMM_NR, and the C products on (`gemm_on`)."""
    sa, sb = a.shape, b.shape
    if len(sa) != 3 or len(sb) != 3 or sa[0] != sb[0] or sa[2] != sb[1] or sb[2] % GEMM_NR:
        return False
    if not (a.is_cpu and b.is_cpu and a.dtype is _F32 and b.dtype is _F32) or not gemm_on():
        return False
    return out is None or (out.is_cpu and out.dtype is _F32 and out.is_contiguous()
                           and out.shape == (sa[0], sa[1], sb[2]))


@contextlib.contextmanager
def recording() -> Iterator[list[Recorded]]:
    """Within: ("bmm", a's shape, b's shape) of every product of the C kernel (`bmm`; "narrow" for
    `narrow`'s) is appended to the list this yields."""
    calls: list[Recorded] = []
    _recorders.append(calls)
    try:
        yield calls
    finally:
        # By identity: two recordings can hold equal lists.
        del _recorders[next(i for i, c in enumerate(_recorders) if c is calls)]


def _check_product(name: str, a: torch.Tensor, b: torch.Tensor, out: torch.Tensor | None) -> None:
    if a.dim() != 3 or b.dim() != 3 or a.shape[0] != b.shape[0] or a.shape[2] != b.shape[1] or \
            b.shape[2] % GEMM_NR:
        raise ValueError(f"{name}: a {tuple(a.shape)} @ b {tuple(b.shape)}: need [n, M, K] @ [n, K, N] with N a "
                         f"multiple of {GEMM_NR}")
    for what, t in (("a", a), ("b", b), ("out", out)):
        if t is not None and (t.dtype != torch.float32 or t.device.type != "cpu" or t.layout != torch.strided):
            raise ValueError(f"{name}: {what} is {t.dtype} {t.layout} on {t.device}; the kernel takes strided "
                             f"float32 CPU tensors")
    shape = (a.shape[0], a.shape[1], b.shape[2])
    if out is not None and (tuple(out.shape) != shape or not out.is_contiguous()):
        raise ValueError(f"{name}: out {tuple(out.shape)} (contiguous: {out.is_contiguous()}) for a contiguous "
                         f"{shape} product")


def bmm(a: torch.Tensor, b: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """a [n, M, K] @ b [n, K, N] in the C kernel, into `out` (contiguous [n, M, N]) or a new tensor.

    The operands may have any strides (transposed views are read in place); N must be a multiple
    of GEMM_NR; `out` must not overlap them. Checks shapes, dtypes and devices (ValueError naming
    them); `mlp_kernel` calls `_gemm` after `gemm_usable` instead, so the hot path checks once.
    """
    _check_product("bmm", a, b, out)
    return _gemm(a, b, out)


def _check_epilogue(name: str, a: torch.Tensor, b: torch.Tensor, rows: dict[str, torch.Tensor | None],
                    columns: dict[str, torch.Tensor | None]) -> None:
    """`rows`: tensors shaped as the product; `columns`: [n, 1, N] ones; each contiguous float32 CPU, or None."""
    shape = (a.shape[0], a.shape[1], b.shape[2])
    for what, t in (*rows.items(), *columns.items()):
        if t is None:
            continue
        want = shape if what in rows else (shape[0], 1, shape[2])
        if tuple(t.shape) != want or not (t.is_cpu and t.dtype is _F32 and t.is_contiguous()):
            raise ValueError(f"{name}: {what} {tuple(t.shape)} {t.dtype} on {t.device} (contiguous: "
                             f"{t.is_contiguous()}); need a contiguous float32 CPU {want}")


def bmm_relu(a: torch.Tensor, b: torch.Tensor, bias: torch.Tensor | None = None, mask: torch.Tensor | None = None,
             out: torch.Tensor | None = None) -> torch.Tensor:
    """relu((a @ b + bias) · mask), a layer without LayerNorm, with the row work in the product's
    store: `bmm`'s operands; bias [n, 1, N] and the dropout mask [n, M, N] may be None. The same
    float32 operations as `bmm` then `bias_mask_relu`, so the same bits."""
    _check_product("bmm_relu", a, b, out)
    _check_epilogue("bmm_relu", a, b, {"mask": mask}, {"bias": bias})
    return _gemm(a, b, out, ((0, a.shape[0], GEMM_RELU, bias, mask, None),))


def bmm_relu_backward(a: torch.Tensor, b: torch.Tensor, act: torch.Tensor, mask: torch.Tensor | None = None,
                      grad_bias: torch.Tensor | None = None, out: torch.Tensor | None = None) -> torch.Tensor:
    """(a @ b > 0 where act > 0, else 0) · mask: the gradient a@b of a layer's output `act`
    [n, M, N] (a layer without LayerNorm) taken back through its ReLU and dropout mask (or None)
    in the product's store, as `relu_backward`; with grad_bias [n, 1, N] also its column sums (each
    column of a member summed by one thread over the rows in order)."""
    _check_product("bmm_relu_backward", a, b, out)
    _check_epilogue("bmm_relu_backward", a, b, {"act": act, "mask": mask}, {"grad_bias": grad_bias})
    return _gemm(a, b, out, ((0, a.shape[0], GEMM_RELU_BACKWARD, act, mask, grad_bias),))


# The product's epilogues: what its store does to the result of a run of members (`_gemm`).
GEMM_RELU, GEMM_RELU_BACKWARD = 1, 2
# (start, stop, kind, bias (GEMM_RELU) or the layer's output (GEMM_RELU_BACKWARD), mask, column sums):
# members [start, stop), each tensor starting at member `start`'s slice, or None.
Epilogue = tuple[int, int, int, "torch.Tensor | None", "torch.Tensor | None", "torch.Tensor | None"]


def _gemm(a: torch.Tensor, b: torch.Tensor, out: torch.Tensor | None,
          runs: Sequence[Epilogue] = ()) -> torch.Tensor:
    """`bmm` without its checks: for operands `gemm_usable` took, of shapes a product has; `runs`:
    the epilogues of the members they name (the rest are stored plain), their tensors as `usable`
    takes them, members' slices shaped as `bmm_relu` and `bmm_relu_backward` take."""
    nb, m, k = a.shape
    n = b.shape[2]
    if out is None:
        out = a.new_empty((nb, m, n))
    if nb and m:
        ep: list[int] = []
        for start, stop, kind, t, mask, sums in runs:
            ep += (start, stop, kind, _ptr(t), _ptr(mask), _ptr(sums))
        library().gemm_batched_v(_args(17 + len(ep))(  # type: ignore[union-attr]
            a.data_ptr(), b.data_ptr(), out.data_ptr(), nb, m, k, n, *a.stride(), *b.stride(), m * n, n,
            torch.get_num_threads(), len(runs), *ep))
    for calls in _recorders:
        calls.append(("bmm", tuple(a.shape), tuple(b.shape)))
    return out


NARROW_MAX = 8  # `narrow`'s widest output.


def narrow_usable(x: torch.Tensor, w: torch.Tensor, bias: torch.Tensor | None = None) -> bool:
    """Whether `narrow` runs x @ w (+ bias) now: [n, M, K] @ [n, K, N] float32 CPU operands with
    N <= NARROW_MAX and x's rows contiguous, a contiguous [n, 1, N] bias or None, and the C products
    on (`gemm_on`)."""
    sx, sw = x.shape, w.shape
    if len(sx) != 3 or len(sw) != 3 or sx[0] != sw[0] or sx[2] != sw[1] or not 0 < sw[2] <= NARROW_MAX:
        return False
    if not (x.is_cpu and w.is_cpu and x.dtype is _F32 and w.dtype is _F32 and x.stride(2) == 1) or not gemm_on():
        return False
    return bias is None or (bias.is_cpu and bias.dtype is _F32 and bias.is_contiguous()
                            and bias.shape == (sx[0], 1, sw[2]))


def narrow(x: torch.Tensor, w: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """x [n, M, K] @ w [n, K, N] (+ bias [n, 1, N]) for N <= NARROW_MAX, a new contiguous [n, M, N],
    in the C kernel: operands as `narrow_usable` takes them (w of any strides)."""
    if not narrow_usable(x, w, bias):
        raise ValueError(f"narrow: x {tuple(x.shape)} (strides {x.stride()}) @ w {tuple(w.shape)}, bias "
                         f"{_shape(bias)}: need float32 CPU [n, M, K] @ [n, K, N <= {NARROW_MAX}], x's rows "
                         f"contiguous, with the C products on")
    return _narrow(x, w, bias)


def _narrow(x: torch.Tensor, w: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """`narrow` without its checks, for operands `narrow_usable` took."""
    nb, m, k = x.shape
    n = w.shape[2]
    out = x.new_empty((nb, m, n))
    if k == 0:
        return out.zero_() if bias is None else out.copy_(bias.expand(nb, m, n))
    if nb and m:
        sx, sw = x.stride(), w.stride()
        packed = x.new_empty(nb * n * k)  # w's columns as contiguous rows, per member.
        library().gemm_narrow_v(_ARGS[16](x.data_ptr(), w.data_ptr(), _ptr(bias), out.data_ptr(),  # type: ignore[union-attr]
                                          packed.data_ptr(), nb, m, k, n, sx[0], sx[1], sw[0], sw[1], sw[2], n,
                                          torch.get_num_threads()))
    for calls in _recorders:
        calls.append(("narrow", tuple(x.shape), tuple(w.shape)))
    return out


def _ptr(t: torch.Tensor | None) -> int:
    return 0 if t is None else t.data_ptr()


def _shape(t: torch.Tensor | None) -> tuple[int, ...] | None:
    return None if t is None else tuple(t.shape)


def _check_rows(name: str, h: torch.Tensor, bias: torch.Tensor | None, mask: torch.Tensor | None,
                *per_member: torch.Tensor) -> None:
    """Shapes that keep the kernel within every buffer; layout (`usable`) is the caller's check."""
    m, _, w = h.shape
    bad = (bias is not None and bias.numel() != m * w) or (mask is not None and mask.shape != h.shape)
    for t in per_member:
        bad = bad or t.numel() != m * w
    if bad:
        raise ValueError(f"{name}: h {tuple(h.shape)}, bias {_shape(bias)}, mask {_shape(mask)}, "
                         f"scale/shift {[tuple(t.shape) for t in per_member]}")


def bias_mask_relu(h: torch.Tensor, bias: torch.Tensor | None, mask: torch.Tensor | None) -> None:
    """h [m, B, H] <- relu((h + bias)·mask) in place; bias [m, 1, H] and mask [m, B, H] may be None."""
    _check_rows("bias_mask_relu", h, bias, mask)
    m, b, w = h.shape
    library().bias_mask_relu_v(_ARGS[7](h.data_ptr(), _ptr(bias), _ptr(mask), m, b, w,  # type: ignore[union-attr]
                                        torch.get_num_threads()))


def ln_relu_forward(h: torch.Tensor, bias: torch.Tensor | None, mask: torch.Tensor | None, scale: torch.Tensor,
                    shift: torch.Tensor, eps: float) -> tuple[torch.Tensor, torch.Tensor]:
    """h [m, B, H] <- relu(LN((h + bias)·mask)·scale + shift) in place; returns n̂ [m, B, H] and 1/σ [m, B, 1]."""
    _check_rows("ln_relu_forward", h, bias, mask, scale, shift)
    m, b, w = h.shape
    n = torch.empty_like(h)
    rstd = h.new_empty((m, b, 1))
    library().ln_relu_forward_v(_ARGS[11](h.data_ptr(), _ptr(bias), _ptr(mask),  # type: ignore[union-attr]
                                          scale.data_ptr(), shift.data_ptr(), n.data_ptr(), rstd.data_ptr(), m, b, w,
                                          torch.get_num_threads()), eps)
    return n, rstd


def ln_relu_backward(grad: torch.Tensor, out: torch.Tensor, n: torch.Tensor, rstd: torch.Tensor,
                     scale: torch.Tensor, mask: torch.Tensor | None,
                     sums: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None) -> torch.Tensor:
    """ln_relu_forward's backward pass, in place on grad [m, B, H] (returned); every tensor as `usable` takes.

    `sums`: contiguous [m, 1, H] tensors to write the gradients of the LN scale, the LN shift and
    the matmul bias into, or None to skip them.
    """
    m, b, w = grad.shape
    _check_rows("ln_relu_backward", grad, None, mask, scale)
    if out.shape != grad.shape or n.shape != grad.shape or rstd.numel() != m * b:
        raise ValueError(f"ln_relu_backward: grad {tuple(grad.shape)}, out {tuple(out.shape)}, "
                         f"n {tuple(n.shape)}, rstd {tuple(rstd.shape)}")
    threads = torch.get_num_threads()
    if sums is not None:
        if any(s.numel() != m * w or not s.is_contiguous() for s in sums):
            raise ValueError(f"ln_relu_backward: sums {[tuple(s.shape) for s in sums]} for {m} members of width {w}")
        scratch = grad.new_empty(threads * m * 3 * w)
        ptrs = [sums[0].data_ptr(), sums[1].data_ptr(), sums[2].data_ptr(), scratch.data_ptr()]
    else:
        ptrs = [0] * 4
    library().ln_relu_backward_v(_ARGS[14](grad.data_ptr(), out.data_ptr(), n.data_ptr(),  # type: ignore[union-attr]
                                           rstd.data_ptr(), scale.data_ptr(), _ptr(mask), *ptrs, m, b, w, threads))
    return grad


def tanh_gaussian_forward(head: torch.Tensor, noise: torch.Tensor, lo: float, hi: float,
                          ) -> tuple[torch.Tensor, torch.Tensor]:
    """a [M, B, A] and log π [M, B] of the tanh-Gaussian sample from the actor head's output head
    [M, B, 2A] (μ, then log σ before its clip to [lo, hi]; any strides) and noise [M, B, A]
    (contiguous): `losses.tanh_gaussian_forward`'s arithmetic in one pass."""
    m, b, two_a = head.shape
    act = two_a // 2
    if two_a != 2 * act or noise.shape != (m, b, act):
        raise ValueError(f"tanh_gaussian_forward: head {tuple(head.shape)}, noise {tuple(noise.shape)}")
    a = noise.new_empty((m, b, act))
    logp = noise.new_empty((m, b))
    library().tanh_gaussian_fwd_v(_ARGS[10](head.data_ptr(), *head.stride(), noise.data_ptr(),  # type: ignore[union-attr]
                                            a.data_ptr(), logp.data_ptr(), m, b, act), lo, hi)
    return a, logp


def tanh_gaussian_backward(head: torch.Tensor, noise: torch.Tensor, a: torch.Tensor, grad_a: torch.Tensor,
                           grad_logp: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    """dL/d(head) [M, B, 2A] of `tanh_gaussian_forward` from dL/da [M, B, A] (contiguous) and
    dL/d log π [M, B] (any strides): the clip passes the log σ gradient where lo ≤ log σ ≤ hi."""
    m, b, two_a = head.shape
    act = two_a // 2
    if noise.shape != (m, b, act) or a.shape != noise.shape or grad_a.shape != noise.shape or \
            grad_logp.shape != (m, b):
        raise ValueError(f"tanh_gaussian_backward: head {tuple(head.shape)}, noise {tuple(noise.shape)}, "
                         f"a {tuple(a.shape)}, grad_a {tuple(grad_a.shape)}, grad_logp {tuple(grad_logp.shape)}")
    grad_head = noise.new_empty((m, b, two_a))
    library().tanh_gaussian_bwd_v(_ARGS[14](head.data_ptr(), *head.stride(), noise.data_ptr(),  # type: ignore[union-attr]
                                            a.data_ptr(), grad_a.data_ptr(), grad_logp.data_ptr(),
                                            *grad_logp.stride(), grad_head.data_ptr(), m, b, act), lo, hi)
    return grad_head


def relu_backward(grad: torch.Tensor, out: torch.Tensor, mask: torch.Tensor | None,
                  grad_bias: torch.Tensor | None) -> torch.Tensor:
    """A layer without LayerNorm, backward, in place on grad [m, B, H] (returned): ReLU's threshold
    on the layer's output `out`, then the dropout mask (or None); with `grad_bias` (a contiguous
    [m, 1, H]) also the matmul bias's gradient, the column sums. Every tensor as `usable` takes."""
    m, b, w = grad.shape
    _check_rows("relu_backward", grad, None, mask)
    if out.shape != grad.shape or (grad_bias is not None and (grad_bias.numel() != m * w
                                                              or not grad_bias.is_contiguous())):
        raise ValueError(f"relu_backward: grad {tuple(grad.shape)}, out {tuple(out.shape)}, "
                         f"grad_bias {_shape(grad_bias)}")
    _relu_backward(grad, out, mask, grad_bias, None, None)
    return grad


def _relu_backward(grad: torch.Tensor, out: torch.Tensor, mask: torch.Tensor | None, grad_bias: torch.Tensor | None,
                   gq: torch.Tensor | None, wq: torch.Tensor | None) -> None:
    m, b, w = grad.shape
    threads = torch.get_num_threads()
    scratch = grad.new_empty(threads * m * w) if grad_bias is not None else None
    library().relu_backward_v(_ARGS[11](grad.data_ptr(), out.data_ptr(), _ptr(mask), _ptr(grad_bias),  # type: ignore[union-attr]
                                        _ptr(scratch), _ptr(gq), _ptr(wq), m, b, w, threads))


def outer_relu_backward(grad_q: torch.Tensor, w: torch.Tensor, out: torch.Tensor, mask: torch.Tensor | None,
                        grad_bias: torch.Tensor | None, into: torch.Tensor | None = None) -> torch.Tensor:
    """`relu_backward` of the gradient grad_q [m, B, 1] · wᵀ (w [m, H, 1]), the gradient a layer of
    one output passes to its input, without that product's own pass: the result, [m, B, H] (into
    `into` where given), is the bits of relu_backward(grad_q * w.transpose(1, 2), ...). Every
    tensor as `usable` takes."""
    m, b, h = out.shape
    if grad_q.shape != (m, b, 1) or w.shape != (m, h, 1) or (into is not None and into.shape != out.shape):
        raise ValueError(f"outer_relu_backward: grad_q {tuple(grad_q.shape)}, w {tuple(w.shape)}, out "
                         f"{tuple(out.shape)}, into {_shape(into)}: need [m, B, 1], [m, H, 1], [m, B, H]")
    _check_rows("outer_relu_backward", out, None, mask)
    if grad_bias is not None and (grad_bias.numel() != m * h or not grad_bias.is_contiguous()):
        raise ValueError(f"outer_relu_backward: grad_bias {_shape(grad_bias)} for out {tuple(out.shape)}")
    grad = torch.empty_like(out) if into is None else into
    _relu_backward(grad, out, mask, grad_bias, grad_q, w)
    return grad


def _check_losses(name: str, q: torch.Tensor, **rows: torch.Tensor | None) -> tuple[int, int, int]:
    """q [K, J, B] and the [K, B] (or, for log_alpha, [K]) tensors beside it: their sizes, or a
    ValueError naming them."""
    if q.dim() != 3:
        raise ValueError(f"{name}: q {tuple(q.shape)}: need [K, J, B]")
    k, j, b = q.shape
    for what, t in rows.items():
        want = (k,) if what == "log_alpha" else (k, b)
        if t is not None and tuple(t.shape) != want:
            raise ValueError(f"{name}: {what} {tuple(t.shape)} for q {tuple(q.shape)}: need {want}")
    return k, j, b


def sac_target(reward: torch.Tensor, terminated: torch.Tensor, next_q: torch.Tensor, next_log_prob: torch.Tensor | None,
               log_alpha: torch.Tensor, gamma: float) -> torch.Tensor:
    """`losses.critic_target` in one pass, with α = exp(log α) [K]: y [K, B]. Every tensor as `usable` takes."""
    k, j, b = _check_losses("sac_target", next_q, reward=reward, terminated=terminated, next_log_prob=next_log_prob,
                            log_alpha=log_alpha)
    y = reward.new_empty((k, b))
    library().sac_target_v(_ARGS[9](reward.data_ptr(), terminated.data_ptr(), next_q.data_ptr(),  # type: ignore[union-attr]
                                    _ptr(next_log_prob), log_alpha.data_ptr(), y.data_ptr(), k, j, b), gamma)
    return y


def sac_critic_grad(q: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """`losses.critic_loss_grad` in one pass: dJ_Q/dq [K, J, B] and its info. Every tensor as `usable` takes."""
    k, j, b = _check_losses("sac_critic_grad", q, target=target)
    grad = q.new_empty((k, j, b))
    info = q.new_empty((k, 3))
    library().sac_critic_grad_v(_ARGS[7](q.data_ptr(), target.data_ptr(), grad.data_ptr(),  # type: ignore[union-attr]
                                         info.data_ptr(), k, j, b))
    return grad, {"critic/loss": info[:, 0], "critic/td_error": info[:, 1], "critic/q": info[:, 2]}


def sac_actor_grad(q: torch.Tensor, log_prob: torch.Tensor, log_alpha: torch.Tensor,
                   ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    """`losses.actor_loss_grads` in one pass, with α = exp(log α) [K]: dJ_π/dq [K, J, B], dJ_π/d log π
    [K, B] and the info. Every tensor as `usable` takes."""
    k, j, b = _check_losses("sac_actor_grad", q, log_prob=log_prob, log_alpha=log_alpha)
    grad_q = q.new_empty((k, j, b))
    grad_logp = q.new_empty((k, b))
    info = q.new_empty((k, 2))
    library().sac_actor_grad_v(_ARGS[9](q.data_ptr(), log_prob.data_ptr(), log_alpha.data_ptr(),  # type: ignore[union-attr]
                                        grad_q.data_ptr(), grad_logp.data_ptr(), info.data_ptr(), k, j, b))
    return grad_q, grad_logp, {"actor/loss": info[:, 0], "actor/entropy": info[:, 1]}


FMA_CHAINS = 12  # Independent FMA chains per thread in `fma_peak` (enough to cover the FMA latency).


FMA_B, FMA_C = 0.999999, 1e-6  # b < 1 and c > 0 keep every chain finite (it tends to c / (1 - b)).


def sparse_mask(mask: torch.Tensor, gaps: torch.Tensor, rate: float, start: int) -> int:
    """One chunk of a dropout mask drawn as its dropped units' gaps (`networks.drop_positions`),
    written in one pass: `gaps` (a contiguous float64 vector of whole numbers ≥ 0) put each drop
    that many units after the first unit following the last one, counting from `start`; start 0
    first sets every unit to 1/(1 − rate). Drops are +0. Returns the next chunk's start, or -1 once
    a drop falls past the end (the mask is then whole). mask: contiguous float32 on the CPU,
    written as a flat vector. A negative or NaN gap raises ValueError (the drops before it are
    written)."""
    if not (mask.is_cpu and mask.dtype is _F32 and mask.is_contiguous()) or gaps.dtype is not torch.float64 \
            or not (gaps.is_cpu and gaps.is_contiguous() and gaps.dim() == 1):
        raise ValueError(f"sparse_mask: mask {mask.dtype} {tuple(mask.shape)} on {mask.device}, gaps "
                         f"{gaps.dtype} {tuple(gaps.shape)} on {gaps.device} (a contiguous float32 mask and "
                         "float64 vector on the CPU)")
    if not 0.0 < rate < 1.0 or not 0 <= start <= mask.numel():
        raise ValueError(f"sparse_mask: rate {rate} (in (0, 1)), start {start} (in [0, {mask.numel()}])")
    lib = library()
    if lib is None:
        raise RuntimeError(f"sparse_mask: the C kernel is unavailable ({_load_error})")
    nxt = lib.sparse_mask_v(_ARGS[5](mask.data_ptr(), mask.numel(), gaps.data_ptr(), gaps.numel(), start),
                            1.0 / (1.0 - rate))
    if nxt == -2:
        raise ValueError("sparse_mask: a gap is negative or NaN (gaps are whole numbers >= 0)")
    return nxt


def fma_peak(rounds: int, threads: int) -> tuple[float, float]:
    """Runs `rounds` rounds of the FMA loop on up to `threads` threads; returns the FLOPs it did
    (counted over the threads the region really had) and the sum of its chains.

    Time the call to get the machine's fused multiply-add peak at that thread count: the rate no
    float32 matrix product on it can beat. Raises RuntimeError if the kernel is unavailable.
    """
    lib = library()
    if lib is None:
        raise RuntimeError(f"the C kernel is unavailable ({_load_error})")
    total = ctypes.c_float()
    started = lib.fma_peak(rounds, threads, FMA_B, FMA_C, ctypes.byref(total))
    return 2.0 * FMA_CHAINS * lib.fma_width() * rounds * started, total.value
