/* TRIDENT's rollout step in one call: Alg. 1 l.6-10 (FGSM on -V in raw space, with dV/ds written out, then
 * the LSTM step on what the agent sees), the actor's mean and the action's draw, for a batch of envs. It is
 * trident_ppo_lstm.rollout_step (update_obs_rms, fgsm_attack, step_lstm, action_dist(...).sample()) written
 * as plain loops, so that a step costs one call instead of ~100 small torch ops; accel.attach checks it
 * against the script's own rollout_step on the live agent before it is used (tests/test_accel.py).
 * float32, row-major. Weights named *_t are transposed, (in, out). Compiled by accel/__init__.py
 * (load_library, CFLAGS): gcc -O3 -march=native -ffast-math (vectorized expf/tanhf) -fopenmp. Loaded after
 * torch, the libgomp.so.1 torch already holds is the one used: these are torch's own intra-op threads and
 * torch.set_num_threads (--threads) sets how many (tested with accel_threads below). */
#include "linear.h"

/* The LSTM cell on `rows` rows: gates (rows, 4H, order i f g o) = hh + x @ w_ih_t, activated in place in
 * act; c = f c_prev + i g, tanh_c = tanh(c), h = o tanh_c. */
static void cell(int rows, int d, int h, const float *x, const float *hh, const float *w_ih_t, const float *c_prev,
                 float *act, float *c, float *tanh_c, float *h_out) {
    linear_t(rows, d, 4 * h, x, w_ih_t, NULL, act);
    for (size_t r = 0; r < (size_t)rows; r++)
        lstm_cell_row(h, act + r * 4 * h, hh + r * 4 * h, c_prev + r * h, c + r * h, tanh_c + r * h, h_out + r * h);
}

/* The step after the statistics' update, for a block of num_envs rows (envs): the rows never meet, so
 * rollout_step gives each OpenMP thread its own block, pointers offset to its first row. */
static void step_rows(int num_envs, int d, int h, int a,
                      const float *obs_raw, const float *h_in, const float *c_in, const float *episode_start,
                      const unsigned char *attack_mask, const float *noise, float eps, int normalized_space, float clip,
                      const float *obs_mean, const float *obs_var,
                      const float *w_ih, const float *w_ih_t, const float *w_hh_t, const float *lstm_bias,
                      const float *critic1_w, const float *critic1_w_t, const float *critic1_b, const float *critic2_w,
                      const float *actor1_w_t, const float *actor1_b, const float *actor2_w_t, const float *actor2_b,
                      const float *action_std,
                      float *obs_seen, float *obs_norm, float *clean_norm, float *h_out, float *c_out, float *features,
                      float *action_mean, float *action, float *work) {
    const size_t B = num_envs, H = h, D = d;
    float *hh = work, *act = hh + B * 4 * H, *hh_att = act + B * 4 * H;  /* work: B * (20 H + 2 D) floats */
    float *h_prev = hh_att + B * 4 * H, *c_prev = h_prev + B * H, *cp_att = c_prev + B * H, *c_tmp = cp_att + B * H;
    float *tanh_c = c_tmp + B * H, *h_clean = tanh_c + B * H, *a1 = h_clean + B * H, *dv_dh = a1 + B * H;
    float *x_att = dv_dh + B * H, *dv_ds = x_att + B * D;
    int att[num_envs], n_att = 0;

    for (size_t e = 0; e < B; e++) {  /* the state is zeroed at an episode start (l.13) */
        const float keep = 1.0f - episode_start[e];
        for (size_t j = 0; j < H; j++) { h_prev[e * H + j] = h_in[e * H + j] * keep; c_prev[e * H + j] = c_in[e * H + j] * keep; }
        for (size_t k = 0; k < D; k++) {
            const float z = (obs_raw[e * D + k] - obs_mean[k]) / sqrtf(obs_var[k] + 1e-8f);
            clean_norm[e * D + k] = obs_norm[e * D + k] = fminf(fmaxf(z, -clip), clip);
            obs_seen[e * D + k] = obs_raw[e * D + k];
        }
        if (eps > 0.0f && attack_mask[e]) att[n_att++] = (int)e;
    }
    linear_t(num_envs, h, 4 * h, h_prev, w_hh_t, lstm_bias, hh);  /* W_hh h_{t-1} + b_hh + b_ih, shared below */

    if (n_att > 0) {  /* l.7-8: dV/ds through the critic, the cell and the clamp, for the attacked envs */
        for (int r = 0; r < n_att; r++) {
            memcpy(x_att + r * D, clean_norm + att[r] * D, sizeof(float) * D);
            memcpy(hh_att + r * 4 * H, hh + att[r] * 4 * H, sizeof(float) * 4 * H);
            memcpy(cp_att + r * H, c_prev + att[r] * H, sizeof(float) * H);
        }
        cell(n_att, d, h, x_att, hh_att, w_ih_t, cp_att, act, c_tmp, tanh_c, h_clean);
        linear_t(n_att, h, h, h_clean, critic1_w_t, critic1_b, a1);
        for (size_t q = 0; q < n_att * H; q++) { const float t = tanhf(a1[q]); a1[q] = (1.0f - t * t) * critic2_w[q % H]; }
        linear_t(n_att, h, h, a1, critic1_w, NULL, dv_dh);  /* dV/dh = ((1 - a1^2) w2) W1 */
        for (int r = 0; r < n_att; r++) {
            float *g4 = act + r * 4 * H;  /* overwritten with dV/d(gate pre-activations) */
            for (size_t j = 0; j < H; j++) {
                const size_t q = r * H + j;
                const float i = g4[j], f = g4[H + j], g = g4[2 * H + j], o = g4[3 * H + j];
                const float dv_dc = dv_dh[q] * o * (1.0f - tanh_c[q] * tanh_c[q]);
                g4[j] = dv_dc * g * i * (1.0f - i);
                g4[H + j] = dv_dc * cp_att[q] * f * (1.0f - f);
                g4[2 * H + j] = dv_dc * i * (1.0f - g * g);
                g4[3 * H + j] = dv_dh[q] * tanh_c[q] * o * (1.0f - o);
            }
        }
        linear_t(n_att, 4 * h, d, act, w_ih, NULL, dv_ds);  /* dV/ds = dV/dgates W_ih, times 1/sqrt(Var) > 0 */
        for (int r = 0; r < n_att; r++) {
            const size_t e = att[r];
            for (size_t k = 0; k < D; k++) {
                const float std = sqrtf(obs_var[k] + 1e-8f), z = (obs_raw[e * D + k] - obs_mean[k]) / std;
                const float grad = (z >= -clip && z <= clip) ? dv_ds[r * D + k] : 0.0f;  /* the clamp passes gradient only inside */
                float delta = -eps * (float)((grad > 0.0f) - (grad < 0.0f));  /* l.8: sign of the gradient of -V */
                if (normalized_space) delta *= std;
                obs_seen[e * D + k] = obs_raw[e * D + k] + delta;
                obs_norm[e * D + k] = fminf(fmaxf((obs_seen[e * D + k] - obs_mean[k]) / std, -clip), clip);
            }
        }
    }
    /* l.10: the step on what the agent sees, then the actor's mean tanh(W2 tanh(W1 h + b1) + b2) */
    cell(num_envs, d, h, obs_norm, hh, w_ih_t, c_prev, act, c_out, tanh_c, h_out);
    linear_t(num_envs, h, h, h_out, actor1_w_t, actor1_b, a1);
    for (size_t q = 0; q < B * H; q++) a1[q] = tanhf(a1[q]);
    linear_t(num_envs, h, a, a1, actor2_w_t, actor2_b, action_mean);
    for (size_t q = 0; q < B * (size_t)a; q++) action_mean[q] = tanhf(action_mean[q]);
    /* a_t ~ N(mean, std): the noise is torch.randn's, the draw of torch.normal(mean, std) */
    for (size_t q = 0; q < B * (size_t)a; q++) action[q] = action_mean[q] + action_std[q % a] * noise[q];
    memcpy(features, h_out, sizeof(float) * B * H);  /* Phi_t into the rollout storage, h_t kept as the state */
}

void rollout_step(int num_envs, int d, int h, int a,
                  const float *obs_raw, const float *h_in, const float *c_in, const float *episode_start,
                  const unsigned char *attack_mask, const float *noise, float eps, int normalized_space, float clip,
                  float *obs_mean, float *obs_var, float *obs_count,
                  const float *w_ih, const float *w_ih_t, const float *w_hh_t, const float *lstm_bias,
                  const float *critic1_w, const float *critic1_w_t, const float *critic1_b, const float *critic2_w,
                  const float *actor1_w_t, const float *actor1_b, const float *actor2_w_t, const float *actor2_b,
                  const float *action_std,
                  float *obs_seen, float *obs_norm, float *clean_norm, float *h_out, float *c_out, float *features,
                  float *action_mean, float *action, float *work) {
#ifdef __SSE__
    /* flush denormals to zero inside this call only (they cost ~100 cycles each in the FMAs and expf); the
     * caller's floating-point mode comes back on return, so no torch op is affected */
    const unsigned int csr = _mm_getcsr();
    _mm_setcsr(csr | 0x8040);  /* FTZ | DAZ */
#endif
    const size_t B = num_envs, D = d;
    /* the running mean/var of the clean observations, updated with this batch first (Welford merge, as
     * Agent.update_obs_rms; statistics of clean observations only) */
    {
        const float n = (float)B, count = *obs_count, total = count + n;
        for (size_t k = 0; k < D; k++) {
            float sum = 0.0f, sq = 0.0f;
            for (size_t e = 0; e < B; e++) sum += obs_raw[e * D + k];
            const float batch_mean = sum / n;
            for (size_t e = 0; e < B; e++) { const float x = obs_raw[e * D + k] - batch_mean; sq += x * x; }
            const float batch_var = sq / n, delta = batch_mean - obs_mean[k];
            obs_var[k] = (obs_var[k] * count + batch_var * n + delta * delta * (count * n / total)) / total;
            obs_mean[k] += delta * (n / total);
        }
        *obs_count = total;
    }
#pragma omp parallel  /* on torch's threads (see the top): each takes a block of envs */
    {
        ROW_BLOCK(num_envs);
        if (r1 > r0) {
            const size_t H = h, A = a;
            step_rows(r1 - r0, d, h, a, obs_raw + r0 * D, h_in + r0 * H, c_in + r0 * H, episode_start + r0, attack_mask + r0, noise + r0 * A,
                      eps, normalized_space, clip, obs_mean, obs_var, w_ih, w_ih_t, w_hh_t, lstm_bias, critic1_w, critic1_w_t, critic1_b,
                      critic2_w, actor1_w_t, actor1_b, actor2_w_t, actor2_b, action_std, obs_seen + r0 * D, obs_norm + r0 * D,
                      clean_norm + r0 * D, h_out + r0 * H, c_out + r0 * H, features + r0 * H, action_mean + r0 * A, action + r0 * A,
                      work + r0 * (20 * H + 2 * D));
        }
        END_ROW_BLOCK;
    }
#ifdef __SSE__
    _mm_setcsr(csr);
#endif
}

/* How many threads a parallel region of this library gets: the test that --threads governs them. */
int accel_threads(void) {
    int n = 0;
#pragma omp parallel
    {
#pragma omp single
        n = omp_get_num_threads();
    }
    return n;
}
