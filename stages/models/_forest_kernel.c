/* Compiled traversal of the flat forest arrays (stages/models/forest_arrays.py), loaded by
 * stages/models/forest_kernel.py through ctypes. Plain C, no Python headers: built by setuptools as an
 * extension-named shared library (see pyproject.toml [tool.setuptools] ext-modules).
 *
 * Nodes are packed 16 bytes each: split feature, float32 threshold (the largest float32 not
 * above the float64 threshold, so `x32 > thr32` iff `x32 > threshold`) and the two children; a
 * leaf points to itself, so a fixed number of steps lands every tree on its leaf.
 *
 * Results are bit-identical to the numpy paths of _forest_arrays.py, whose sums this code
 * reproduces with numpy's pairwise summation (8 accumulators up to 128 elements, halves
 * rounded down to multiples of 8 above):
 *   gf_predict_one   == traverse_one:   acc0 + the exit-value array's sum (its
 *                                        (n_steps, n_init) layout: a leaf's value at its slot,
 *                                        zeros elsewhere), mode `one_sum_first`;
 *   gf_predict_batch == traverse_batch: per tree group add.reduceat (mode `group_sum_first`),
 *                                        the groups added in order from 0.
 * Mode 0 is `pairwise(a)` (numpy 2.x `ndarray.sum`), mode 1 is `a[0] + pairwise(a[1:])`
 * (numpy's reduceat, which starts from the first element); stages/models/forest_kernel.py probes numpy
 * once for the mode of each. No -ffast-math: the order of the additions is the point.
 */
#include <float.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* Exact IEEE double additions in source order, or no kernel (the build is optional: the
 * package then installs without it and uses the numpy traversal). */
#if defined(__FAST_MATH__) || defined(__FINITE_MATH_ONLY__) && __FINITE_MATH_ONLY__
#error "_forest_kernel.c must not be built with -ffast-math: it reproduces numpy's sums"
#endif
#if defined(FLT_EVAL_METHOD) && FLT_EVAL_METHOD != 0
#error "_forest_kernel.c needs FLT_EVAL_METHOD 0 (SSE2 / no x87 excess precision)"
#endif

#define GF_KERNEL_ABI 1  /* bump with any change of the exports or of gf_forest */

typedef struct {
    int32_t feature;
    float thr;
    int32_t child[2]; /* [0]: x <= thr (left), [1]: x > thr (right) */
} gf_node;

typedef struct {
    const gf_node *nodes;        /* (M,) packed nodes */
    const double *value;         /* (M,) w_t * p_leaf at leaves, 0 elsewhere */
    const int32_t *roots;        /* (T,) */
    const int32_t *depth;        /* (T,) deepest leaf of each tree: steps of its traversal */
    const int32_t *slot;         /* (M,) single-row: a leaf's index in the exit-value array,
                                    -1 for root leaves (summed in acc0) and internal nodes */
    const int64_t *group_start;  /* (G + 1,) first tree of each batch group; last entry T */
    int64_t n_trees;
    int64_t n_groups;
    int64_t n_slots;             /* n_steps * n_init of the single-row path */
    int64_t n_features;
    double acc0;                 /* sum of the root-leaf trees' values (single-row path) */
    int32_t one_sum_first;       /* summation mode of the single-row exit-value array */
    int32_t group_sum_first;     /* summation mode of a batch tree group */
} gf_forest;

/* Trees (single row) or rows (batch) advanced together: independent dependent-load chains. */
#ifndef GF_LANES
#define GF_LANES 16
#endif
/* Exit-value array of the single-row path on the stack up to this many doubles (32 KiB). */
#define GF_STACK_SLOTS 4096
/* Rows per chunk of the batch path: each tree is run over all of them (its nodes stay in
 * cache), their leaf values buffered one tree group at a time. */
#ifndef GF_ROWS_PER_CHUNK
#define GF_ROWS_PER_CHUNK 256
#endif

#if defined(_WIN32)
#define GF_EXPORT __declspec(dllexport)
#elif defined(__GNUC__)
#define GF_EXPORT __attribute__((visibility("default")))
#else
#define GF_EXPORT
#endif

GF_EXPORT int gf_abi_version(void) { return GF_KERNEL_ABI; }
GF_EXPORT int64_t gf_forest_struct_size(void) { return (int64_t)sizeof(gf_forest); }

/* numpy's pairwise summation (numpy/_core/src/umath/loops_utils.h.src, PW_BLOCKSIZE 128). */
static double pairwise_sum(const double *a, int64_t n, int64_t stride)
{
    if (n < 8) {
        double res = 0.;
        for (int64_t i = 0; i < n; i++) res += a[i * stride];
        return res;
    }
    else if (n <= 128) {
        double r[8], res;
        int64_t i;
        for (int j = 0; j < 8; j++) r[j] = a[j * stride];
        for (i = 8; i < n - (n % 8); i += 8)
            for (int j = 0; j < 8; j++) r[j] += a[(i + j) * stride];
        res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for (; i < n; i++) res += a[i * stride];
        return res;
    }
    else {
        int64_t n2 = n / 2;
        n2 -= n2 % 8;
        return pairwise_sum(a, n2, stride) + pairwise_sum(a + n2 * stride, n - n2, stride);
    }
}

/* numpy's add-reduction of n elements: mode 0 pairwise(a), mode 1 a[0] + pairwise(a[1:]). */
static double numpy_sum(const double *a, int64_t n, int64_t stride, int first)
{
    if (n <= 0) return 0.;
    if (first) return a[0] + pairwise_sum(a + stride, n - 1, stride);
    return pairwise_sum(a, n, stride);
}

/* For the loader's probe of numpy's summation order. */
GF_EXPORT double gf_numpy_sum(const double *a, int64_t n, int32_t first)
{
    return numpy_sum(a, n, 1, first);
}

/* Leaves of trees t0 .. t0 + nl - 1 (nl <= GF_LANES) for one row: the trees advance together
 * (independent chains of dependent loads), each for the deepest of their depths. */
static inline void walk_trees(const gf_forest *F, const float *x, int64_t t0, int nl,
                              int32_t *leaf)
{
    const gf_node *nodes = F->nodes;
    int32_t steps = 0;
    for (int j = 0; j < nl; j++) {
        leaf[j] = F->roots[t0 + j];
        if (F->depth[t0 + j] > steps) steps = F->depth[t0 + j];
    }
    if (nl == GF_LANES) {
        for (int32_t s = 0; s < steps; s++)
            for (int j = 0; j < GF_LANES; j++) {
                const gf_node *nd = nodes + leaf[j];
                leaf[j] = nd->child[x[nd->feature] > nd->thr];
            }
    } else {
        for (int32_t s = 0; s < steps; s++)
            for (int j = 0; j < nl; j++) {
                const gf_node *nd = nodes + leaf[j];
                leaf[j] = nd->child[x[nd->feature] > nd->thr];
            }
    }
}

/* p_RF of one float32 row (n_features,). NaN only if the scratch allocation failed. */
GF_EXPORT double gf_predict_one(const gf_forest *F, const float *x)
{
    const int64_t T = F->n_trees, L = F->n_slots;
    double stack_buf[GF_STACK_SLOTS];
    double *buf = stack_buf;
    double res;

    if (L == 0) return F->acc0;
    if (L > GF_STACK_SLOTS) {
        buf = (double *)malloc((size_t)L * sizeof(double));
        if (!buf) return NAN;
    }
    memset(buf, 0, (size_t)L * sizeof(double));
    for (int64_t t0 = 0; t0 < T; t0 += GF_LANES) {
        int32_t leaf[GF_LANES];
        const int nl = (T - t0 < GF_LANES) ? (int)(T - t0) : GF_LANES;
        walk_trees(F, x, t0, nl, leaf);
        for (int j = 0; j < nl; j++) {
            const int32_t sl = F->slot[leaf[j]];
            if (sl >= 0) buf[sl] = F->value[leaf[j]];
        }
    }
    res = numpy_sum(buf, L, 1, F->one_sum_first);
    if (buf != stack_buf) free(buf);
    return F->acc0 + res;
}

/* p_RF of n float32 rows (n, n_features), C-contiguous, into out (n,).
 * Returns 0, or -1 if the scratch allocation failed (out untouched then). */
GF_EXPORT int gf_predict_batch(const gf_forest *F, const float *x, int64_t n, double *out)
{
    const gf_node *nodes = F->nodes;
    const int64_t nf = F->n_features;
    const int64_t R = n < GF_ROWS_PER_CHUNK ? n : GF_ROWS_PER_CHUNK;
    int64_t gmax = 0;
    double *leafval, *acc;

    if (n <= 0) return 0;
    for (int64_t g = 0; g < F->n_groups; g++) {
        int64_t gs = F->group_start[g + 1] - F->group_start[g];
        if (gs > gmax) gmax = gs;
    }
    leafval = (double *)malloc((size_t)(R * gmax + R) * sizeof(double));
    if (!leafval) return -1;
    acc = leafval + R * gmax;
    for (int64_t r0 = 0; r0 < n; r0 += R) {
        const int64_t nr = (n - r0 < R) ? n - r0 : R;
        const int64_t full = nr - nr % GF_LANES;
        const float *xc = x + r0 * nf;
        for (int64_t i = 0; i < nr; i++) acc[i] = 0.;
        for (int64_t g = 0; g < F->n_groups; g++) {
            const int64_t g0 = F->group_start[g], gs = F->group_start[g + 1] - g0;
            /* Tree-major over whole lanes of rows: one tree's nodes stay in cache over the
             * rows of the chunk. */
            for (int64_t t = g0; t < g0 + gs; t++) {
                const int32_t root = F->roots[t], steps = F->depth[t];
                for (int64_t i0 = 0; i0 < full; i0 += GF_LANES) {
                    int32_t node[GF_LANES];
                    const float *xr[GF_LANES];
                    for (int j = 0; j < GF_LANES; j++) {
                        node[j] = root;
                        xr[j] = xc + (i0 + j) * nf;
                    }
                    for (int32_t s = 0; s < steps; s++)
                        for (int j = 0; j < GF_LANES; j++) {
                            const gf_node *nd = nodes + node[j];
                            node[j] = nd->child[xr[j][nd->feature] > nd->thr];
                        }
                    for (int j = 0; j < GF_LANES; j++)
                        leafval[(i0 + j) * gs + (t - g0)] = F->value[node[j]];
                }
            }
            /* The last nr % GF_LANES rows (all rows of a small call): lanes of trees. */
            for (int64_t i = full; i < nr; i++)
                for (int64_t t0 = g0; t0 < g0 + gs; t0 += GF_LANES) {
                    int32_t leaf[GF_LANES];
                    const int nl = (g0 + gs - t0 < GF_LANES) ? (int)(g0 + gs - t0) : GF_LANES;
                    walk_trees(F, xc + i * nf, t0, nl, leaf);
                    for (int j = 0; j < nl; j++)
                        leafval[i * gs + (t0 - g0) + j] = F->value[leaf[j]];
                }
            /* add.reduceat of the group, added to the rows' sums in group order (from 0). */
            for (int64_t i = 0; i < nr; i++)
                acc[i] += numpy_sum(leafval + i * gs, gs, 1, F->group_sum_first);
        }
        for (int64_t i = 0; i < nr; i++) out[r0 + i] = acc[i];
    }
    free(leafval);
    return 0;
}
