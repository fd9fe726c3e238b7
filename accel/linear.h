/* The rollout step's building blocks: float32 row-major matmuls on AVX-512-sized vectors (GCC vector extensions, so
 * the compiler picks the instructions -march=native allows) and the LSTM cell's elementwise part. */
#include <math.h>
#include <string.h>
#include <omp.h>
#ifdef __SSE__
#include <xmmintrin.h>
#endif

/* In an OpenMP parallel region: this thread's rows r0..r1-1 of B (contiguous blocks, one per thread), with
 * denormals flushed to zero in this thread for the block only (see rollout_step.c; the mode is per thread). */
#ifdef __SSE__
#define ROW_BLOCK(B)                                                                                      \
    const int threads = omp_get_num_threads(), r0 = (B) * omp_get_thread_num() / threads,                 \
              r1 = (B) * (omp_get_thread_num() + 1) / threads;                                             \
    const unsigned int csr = _mm_getcsr();                                                                \
    _mm_setcsr(csr | 0x8040)
#define END_ROW_BLOCK _mm_setcsr(csr)
#else
#define ROW_BLOCK(B)                                                                                      \
    const int threads = omp_get_num_threads(), r0 = (B) * omp_get_thread_num() / threads,                 \
              r1 = (B) * (omp_get_thread_num() + 1) / threads
#define END_ROW_BLOCK
#endif

static inline float sigmoidf(float x) { return 1.0f / (1.0f + expf(-x)); }

typedef float v16 __attribute__((vector_size(64)));  /* 16 floats: one AVX-512 register, two AVX2 ones */
static inline v16 load16(const float *p) { v16 v; memcpy(&v, p, sizeof v); return v; }

/* R rows x 32 columns of y = bias + x @ panel, accumulated in 2R registers while the panel (k, 32) streams
 * once from memory; R is a constant at each call, so the loops over it unroll. */
static inline __attribute__((always_inline)) void panel_block(int R, int k, int n, const float *restrict x, const float *restrict panel,
                                                              v16 b0, v16 b1, float *restrict y) {
    v16 acc[8][2];
    for (int r = 0; r < R; r++) { acc[r][0] = b0; acc[r][1] = b1; }
    for (int j = 0; j < k; j++) {
        const v16 w0 = load16(panel + (size_t)j * 32), w1 = load16(panel + (size_t)j * 32 + 16);
        for (int r = 0; r < R; r++) {
            const float xv = x[(size_t)r * k + j];
            acc[r][0] += xv * w0;
            acc[r][1] += xv * w1;
        }
    }
    for (int r = 0; r < R; r++) memcpy(y + (size_t)r * n, acc[r], sizeof acc[r]);
}

/* y (rows, n) = bias + x (rows, k) @ w (k, n); bias may be NULL (zero). When n is a multiple of 32, w comes
 * packed in panels of 32 columns (accel.pack_panels: panel p holds columns 32p..32p+31 of
 * every row, contiguous), so each panel streams from memory in order while 8 rows x 32 columns
 * accumulate in registers. Otherwise w is plain row-major. */
static void linear_t(int rows, int k, int n, const float *restrict x, const float *restrict w,
                     const float *restrict bias, float *restrict y) {
    if (n % 32 != 0) {
        for (int r = 0; r < rows; r++) {
            float *restrict yr = y + (size_t)r * n;
            for (int i = 0; i < n; i++) yr[i] = bias ? bias[i] : 0.0f;
            for (int j = 0; j < k; j++) {
                const float xv = x[(size_t)r * k + j];
                for (int i = 0; i < n; i++) yr[i] += xv * w[(size_t)j * n + i];
            }
        }
        return;
    }
    for (int c0 = 0; c0 < n; c0 += 32) {
        const float *restrict panel = w + (size_t)c0 * k;  /* (k, 32) */
        const v16 b0 = bias ? load16(bias + c0) : (v16){0}, b1 = bias ? load16(bias + c0 + 16) : (v16){0};
        int r0 = 0;
        for (; r0 + 8 <= rows; r0 += 8) panel_block(8, k, n, x + (size_t)r0 * k, panel, b0, b1, y + (size_t)r0 * n + c0);
        if (r0 + 4 <= rows) { panel_block(4, k, n, x + (size_t)r0 * k, panel, b0, b1, y + (size_t)r0 * n + c0); r0 += 4; }
        for (; r0 < rows; r0++) panel_block(1, k, n, x + (size_t)r0 * k, panel, b0, b1, y + (size_t)r0 * n + c0);
    }
}

/* One row of the LSTM cell (nn.LSTM, gate order i f g o): gates (4H) += add (4H) are the pre-activations,
 * activated in place; c = f c_prev + i g, tanh_c = tanh(c), h = o tanh_c. The pointers are restrict: they
 * never overlap, and saying so is what lets GCC vectorize these loops when H is not known at compile time. */
static inline void lstm_cell_row(int H, float *restrict gates, const float *restrict add, const float *restrict c_prev,
                                 float *restrict c, float *restrict tanh_c, float *restrict h) {
    for (int j = 0; j < 4 * H; j++) gates[j] += add[j];
    for (int j = 0; j < 2 * H; j++) gates[j] = sigmoidf(gates[j]);
    for (int j = 2 * H; j < 3 * H; j++) gates[j] = tanhf(gates[j]);
    for (int j = 3 * H; j < 4 * H; j++) gates[j] = sigmoidf(gates[j]);
    for (int j = 0; j < H; j++) {
        c[j] = gates[H + j] * c_prev[j] + gates[j] * gates[2 * H + j];
        tanh_c[j] = tanhf(c[j]);
        h[j] = gates[3 * H + j] * tanh_c[j];
    }
}
