/* The two recurrences of nn.LSTM (one layer, gate order i f g o) over a whole sequence, forward and
 * backward, for the update's TBPTT unroll (trident_ppo_lstm.LSTMSequence). Only the part that must run
 * step by step is here: the input projection x W_ih^T and the weight gradients are single large matmuls
 * that torch does before and after. The rows (sequences) of a batch never meet, so each function runs the
 * rows of its block only, one block per OpenMP thread: no thread waits on another inside a call. Built
 * with -fopenmp, loaded after torch: the libgomp.so.1 torch already holds is the one used, so these are
 * torch's own intra-op threads and torch.set_num_threads sets how many.
 * tests/test_kernel.py checks output and gradients equal to nn.LSTM.
 * float32, row-major; (T, B, ...) tensors are contiguous. Compiled with rollout_step.c (see there). */
#include "linear.h"

/* Forward. x_proj (T, B, 4H) = x W_ih^T + b_ih + b_hh; w_hh_t = W_hh^T (H, 4H) packed by pack_panels.
 * Writes h (T, B, H) (the output), c and tanh(c) (T, B, H) and the activated gates (T, B, 4H), kept for the
 * backward. The final state is h[T-1], c[T-1]. */
static void forward_rows(int T, int B, int H, int r0, int r1, const float *x_proj, const float *h0, const float *c0, const float *w_hh_t,
                         float *h, float *c, float *tanh_c_all, float *gates) {
    const size_t G = 4 * (size_t)H, BH = (size_t)B * H;
    for (int t = 0; t < T; t++) {
        const float *h_prev = t ? h + (t - 1) * BH : h0, *c_prev = t ? c + (t - 1) * BH : c0;
        float *a = gates + t * B * G, *ct = c + t * BH, *ht = h + t * BH, *tanh_c = tanh_c_all + t * BH;
        linear_t(r1 - r0, H, 4 * H, h_prev + r0 * H, w_hh_t, NULL, a + r0 * G);  /* h_{t-1} W_hh^T */
        for (size_t r = r0; r < (size_t)r1; r++)
            lstm_cell_row(H, a + r * G, x_proj + (t * B + r) * G, c_prev + r * H, ct + r * H, tanh_c + r * H, ht + r * H);
    }
}

void lstm_sequence_forward(int T, int B, int H, const float *x_proj, const float *h0, const float *c0, const float *w_hh_t,
                           float *h, float *c, float *tanh_c, float *gates) {
#pragma omp parallel
    {
        ROW_BLOCK(B);
        forward_rows(T, B, H, r0, r1, x_proj, h0, c0, w_hh_t, h, c, tanh_c, gates);
        END_ROW_BLOCK;
    }
}

/* One row of the cell's backward: from dh_t (the output's gradient plus the recurrent one) and dc_next, the
 * gradient of the gate pre-activations (4H) and, in place, dc_next := dL/dc_{t-1}. restrict: see lstm_cell_row. */
static inline void lstm_cell_row_backward(int H, const float *restrict dh_out, const float *restrict dh_rec, float *restrict dc_next,
                                          const float *restrict gates, const float *restrict c_prev, const float *restrict tanh_c,
                                          float *restrict dgates) {
    for (int j = 0; j < H; j++) {
        const float i = gates[j], f = gates[H + j], g = gates[2 * H + j], o = gates[3 * H + j];
        const float dh_t = dh_out[j] + dh_rec[j], dc = dc_next[j] + dh_t * o * (1.0f - tanh_c[j] * tanh_c[j]);
        dgates[j] = dc * g * i * (1.0f - i);
        dgates[H + j] = dc * c_prev[j] * f * (1.0f - f);
        dgates[2 * H + j] = dc * i * (1.0f - g * g);
        dgates[3 * H + j] = dh_t * tanh_c[j] * o * (1.0f - o);
        dc_next[j] = dc * f;
    }
}

/* Backward through time. dh (T, B, H) is the gradient of the output (the final state's is zero: the update
 * reads only the output); w_hh = W_hh (4H, H) packed by pack_panels; c0, c, tanh_c and gates as the forward
 * left them. Writes dgates (T, B, 4H), the gradient of the gate pre-activations (for the weight and input
 * gradients, which are matmuls over all steps), and dh0, dc0 (B, H). work: 2 B H floats. */
static void backward_rows(int T, int B, int H, int r0, int r1, const float *dh, const float *c0, const float *c, const float *tanh_c,
                          const float *gates, const float *w_hh, float *dgates, float *dh0, float *dc0, float *work) {
    const size_t G = 4 * (size_t)H, BH = (size_t)B * H;
    float *dh_rec = work, *dc_next = work + BH;  /* the gradient flowing into step t from step t + 1 */
    for (size_t r = r0; r < (size_t)r1; r++) {
        memset(dh_rec + r * H, 0, sizeof(float) * H);
        memset(dc_next + r * H, 0, sizeof(float) * H);
    }
    for (int t = T - 1; t >= 0; t--) {
        const float *c_prev = t ? c + (t - 1) * BH : c0;
        for (size_t r = r0; r < (size_t)r1; r++)
            lstm_cell_row_backward(H, dh + t * BH + r * H, dh_rec + r * H, dc_next + r * H, gates + (t * B + r) * G, c_prev + r * H,
                                   tanh_c + t * BH + r * H, dgates + (t * B + r) * G);
        linear_t(r1 - r0, 4 * H, H, dgates + (t * B + r0) * G, w_hh, NULL, dh_rec + r0 * H);  /* dL/dh_{t-1}: dgates W_hh */
    }
    memcpy(dh0 + r0 * H, dh_rec + r0 * H, sizeof(float) * (r1 - r0) * H);
    memcpy(dc0 + r0 * H, dc_next + r0 * H, sizeof(float) * (r1 - r0) * H);
}

void lstm_sequence_backward(int T, int B, int H, const float *dh, const float *c0, const float *c, const float *tanh_c,
                            const float *gates, const float *w_hh, float *dgates, float *dh0, float *dc0, float *work) {
#pragma omp parallel
    {
        ROW_BLOCK(B);
        backward_rows(T, B, H, r0, r1, dh, c0, c, tanh_c, gates, w_hh, dgates, dh0, dc0, work);
        END_ROW_BLOCK;
    }
}
