/* Rigid KPConv aggregation on the CPU, with its kernel influences computed in place.
 *
 * For query m, neighbour h (support point s = neighbors[m, h]) and kernel point k, the influence is
 * w = max(0, 1 - |(s_points[s] - q_points[m]) - kernel[k]| / sigma), and the aggregation is
 *
 *     out[m, k, :] = sum_h w(m, k, h) * feats[s, :]
 *
 * (padding neighbours, s >= num_support, contribute nothing). The PyTorch path (``kpconv.py``) builds the
 * (M, K, H) influences and the (M, H, C) gathered features as tensors and contracts them with a batched
 * matrix product; here neither is stored, and the zero influences (most (k, h) pairs: a kernel point reaches
 * sigma, the neighbourhood is larger) are skipped. The backward pass scatters
 *
 *     grad_feats[s, :] += sum_k w(m, k, h) * grad_out[m, k, :]
 *
 * into one buffer per thread, summed in a fixed order, so a result depends on the thread count only.
 *
 * Built by dmm_align/models/point/native.py (cc -O3 -march=native -fno-math-errno -shared -fPIC -pthread);
 * called through ctypes with contiguous float32 / int64 buffers.
 */
#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define MAX_KERNEL 64
#define LANES 16
#define MAX_THREADS 64

typedef struct {
    const float *feats;      /* (N, C) support features (forward) */
    const float *grad_out;   /* (M, K, C) gradient in the aggregation (backward) */
    const float *q_points;   /* (M, 3) */
    const float *s_points;   /* (N, 3) */
    const int64_t *neighbors;/* (M, H), padded with N */
    const float *kernel_t;   /* (3, KP): kernel x, y, z rows, padded to KP lanes with far points */
    float inv_sigma;
    int64_t num_support, num_neighbors, kernel_size, kernel_padded, channels;
    int64_t begin, end;      /* this thread's queries */
    float *out;              /* forward: (M, K, C); backward: this thread's (N, C) buffer */
} Task;

/* Influences w[0..K) of support point s on the kernel of query m; returns whether any is nonzero. */
static inline int influences(const Task *t, int64_t m, int64_t s, float *w) {
    const float *q = t->q_points + 3 * m, *p = t->s_points + 3 * s;
    const float ox = p[0] - q[0], oy = p[1] - q[1], oz = p[2] - q[2];
    /* over the padded kernel (a multiple of 16 lanes: one AVX-512 vector for K <= 16, no scalar remainder) */
    const int64_t lanes = t->kernel_padded;
    const float *kx = t->kernel_t, *ky = kx + lanes, *kz = ky + lanes;
    const float inv_sigma = t->inv_sigma;
    int any = 0;
    for (int64_t k = 0; k < lanes; ++k) {
        const float dx = ox - kx[k], dy = oy - ky[k], dz = oz - kz[k];
        const float v = 1.0f - sqrtf(dx * dx + dy * dy + dz * dz) * inv_sigma;
        w[k] = v > 0.0f ? v : 0.0f;
        any |= v > 0.0f;
    }
    return any;
}

typedef float v8 __attribute__((vector_size(32)));  /* 8 float32 lanes: one AVX2 register */

static inline v8 load8(const float *p) { v8 v; memcpy(&v, p, sizeof v); return v; }
static inline void store8(float *p, v8 v) { memcpy(p, &v, sizeof v); }

/* a[0..C) += w * x[0..C), 8 lanes at a time */
static inline void axpy(float *restrict a, const float *restrict x, float w, int64_t C) {
    int64_t c = 0;
    for (; c + 8 <= C; c += 8) store8(a + c, load8(a + c) + w * load8(x + c));
    for (; c < C; ++c) a[c] += w * x[c];
}

static void *forward_range(void *arg) {
    const Task *t = (const Task *)arg;
    const int64_t K = t->kernel_size, C = t->channels, H = t->num_neighbors;
    float w[MAX_KERNEL];
    for (int64_t m = t->begin; m < t->end; ++m) {
        float *acc = t->out + m * K * C;
        memset(acc, 0, sizeof(float) * K * C);
        const int64_t *row = t->neighbors + m * H;
        for (int64_t h = 0; h < H; ++h) {
            const int64_t s = row[h];
            if (s < 0 || s >= t->num_support || !influences(t, m, s, w)) continue;
            const float *f = t->feats + s * C;
            /* no test of w[k] == 0: about two thirds of the influences are, in no predictable order, and a
             * mispredicted branch costs more than the multiply-adds it skips */
            if (C == 1) {
                for (int64_t k = 0; k < K; ++k) acc[k] += w[k] * f[0];
            } else {
                for (int64_t k = 0; k < K; ++k) axpy(acc + k * C, f, w[k], C);
            }
        }
    }
    return NULL;
}

static void *backward_range(void *arg) {
    const Task *t = (const Task *)arg;
    const int64_t K = t->kernel_size, C = t->channels, H = t->num_neighbors;
    float w[MAX_KERNEL];
    for (int64_t m = t->begin; m < t->end; ++m) {
        const float *g = t->grad_out + m * K * C;
        const int64_t *row = t->neighbors + m * H;
        for (int64_t h = 0; h < H; ++h) {
            const int64_t s = row[h];
            if (s < 0 || s >= t->num_support || !influences(t, m, s, w)) continue;
            /* sum over the kernel points in registers, 8 channels at a time, then one update of the row */
            float *dst = t->out + s * C;
            int64_t c = 0;
            for (; c + 8 <= C; c += 8) {
                v8 v = load8(g + c) * w[0];
                for (int64_t k = 1; k < K; ++k) v += w[k] * load8(g + k * C + c);
                store8(dst + c, load8(dst + c) + v);
            }
            for (; c < C; ++c) {
                float v = 0.0f;
                for (int64_t k = 0; k < K; ++k) v += w[k] * g[k * C + c];
                dst[c] += v;
            }
        }
    }
    return NULL;
}

/* Splits the queries into `threads` contiguous ranges and runs `body` on each; returns 0 on success. */
static int run_ranges(Task *tasks, int threads, int64_t num_queries, void *(*body)(void *)) {
    pthread_t handles[MAX_THREADS];
    const int64_t step = (num_queries + threads - 1) / threads;
    for (int i = 0; i < threads; ++i) {
        tasks[i].begin = i * step < num_queries ? i * step : num_queries;
        tasks[i].end = (i + 1) * step < num_queries ? (i + 1) * step : num_queries;
    }
    int started = 1;
    for (int i = 1; i < threads; ++i, ++started)
        if (pthread_create(&handles[i], NULL, body, &tasks[i]) != 0) break;
    for (int i = started; i < threads; ++i) body(&tasks[i]); /* threads that could not start run here */
    body(&tasks[0]);
    for (int i = 1; i < started; ++i) pthread_join(handles[i], NULL);
    return 0;
}

/* 0 for supported kernel sizes and thread counts (the threads then capped at the queries), else a code. */
static int check_sizes(int64_t kernel_size, int64_t kernel_padded, int64_t num_queries, int *threads) {
    if (kernel_size < 1 || kernel_padded < kernel_size || kernel_padded > MAX_KERNEL || kernel_padded % LANES)
        return 1;
    if (*threads < 1 || *threads > MAX_THREADS) return 2;
    if (*threads > num_queries) *threads = num_queries > 0 ? (int)num_queries : 1;
    return 0;
}

/* out (M, K, C) = the aggregation; returns 0, or a nonzero code for unsupported sizes. */
int kpconv_aggregate_forward(const float *feats, const float *q_points, const float *s_points,
                             const int64_t *neighbors, const float *kernel_t, float sigma,
                             int64_t num_queries, int64_t num_support, int64_t num_neighbors,
                             int64_t kernel_size, int64_t kernel_padded, int64_t channels, int threads, float *out) {
    const int code = check_sizes(kernel_size, kernel_padded, num_queries, &threads);
    if (code) return code;
    Task tasks[MAX_THREADS];
    for (int i = 0; i < threads; ++i) {
        tasks[i] = (Task){feats, NULL, q_points, s_points, neighbors, kernel_t, 1.0f / sigma,
                          num_support, num_neighbors, kernel_size, kernel_padded, channels, 0, 0, out};
    }
    return run_ranges(tasks, threads, num_queries, forward_range);
}

/* grad_feats (N, C) = the aggregation's gradient in the support features (overwritten); returns 0, or a
 * nonzero code for unsupported sizes or a failed allocation. */
int kpconv_aggregate_backward(const float *grad_out, const float *q_points, const float *s_points,
                              const int64_t *neighbors, const float *kernel_t, float sigma,
                              int64_t num_queries, int64_t num_support, int64_t num_neighbors,
                              int64_t kernel_size, int64_t kernel_padded, int64_t channels, int threads, float *grad_feats) {
    const int code = check_sizes(kernel_size, kernel_padded, num_queries, &threads);
    if (code) return code;
    const size_t buffer = (size_t)num_support * (size_t)channels;
    float *extra = NULL;
    if (threads > 1 && buffer > 0) {
        extra = (float *)calloc(buffer * (size_t)(threads - 1), sizeof(float));
        if (!extra) return 3;
    }
    memset(grad_feats, 0, sizeof(float) * buffer);
    Task tasks[MAX_THREADS];
    for (int i = 0; i < threads; ++i) {
        float *dst = i == 0 || !extra ? grad_feats : extra + buffer * (size_t)(i - 1);
        tasks[i] = (Task){NULL, grad_out, q_points, s_points, neighbors, kernel_t, 1.0f / sigma,
                          num_support, num_neighbors, kernel_size, kernel_padded, channels, 0, 0, dst};
    }
    run_ranges(tasks, threads, num_queries, backward_range);
    for (int i = 1; extra && i < threads; ++i) {
        const float *src = extra + buffer * (size_t)(i - 1);
        for (size_t j = 0; j < buffer; ++j) grad_feats[j] += src[j];
    }
    free(extra);
    return 0;
}
