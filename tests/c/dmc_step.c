/* The DMC step of firmware/dmc.py (`_Dmc.update`, one motor) in C99, driven by a generated gain
 * header: compiled by tests/test_dmc.py with -DDMC_HEADER="path/to/table.h".
 *
 * stdin:  NSEG, then NSEG torques (table torque format), NSEG-1 segment ends (encoder counts),
 *         then ref0 ref1 vlim_q inv_step_q, then NSTEPS and per step: speed_q current_q distance.
 * stdout: one setpoint (Q16) per step.
 * Products are formed in int64 and shifted arithmetically with rounding, as the Python does
 * (gcc's >> on a negative int64 floors like Python's). */
#include <stdint.h>
#include <stdio.h>
#include DMC_HEADER

#define SH_E_TAU (DMC_SH_E + DMC_SH_TAU - 16)
#define SH_P_TAU (DMC_SH_P + DMC_SH_TAU - 16)

static int32_t tau[DMC_MAX_SEGMENTS];
static int64_t ends[DMC_MAX_SEGMENTS];
static int nseg;
static int32_t ref[2], vlim_q, inv_step_q;
static int32_t x[2], bias[2];

static int64_t rsh(int64_t v, int s) { return s > 0 ? (v + ((int64_t)1 << (s - 1))) >> s : v; }

static int32_t sat32(int64_t v) {
    return v > INT32_MAX ? INT32_MAX : v < INT32_MIN ? INT32_MIN : (int32_t)v;
}

static int64_t preview(int64_t dist, int32_t *d0) {
    int64_t acc = 0;
    int i0 = 0, have = 0, j;
    for (j = 0; j < nseg; j++) {
        int i1 = DMC_NP;
        if (j < nseg - 1) {
            int64_t ahead = ends[j] - dist, idx;
            if (ahead <= 0) continue;
            idx = (ahead * inv_step_q + 0xFFFF) >> 16;
            i1 = idx > DMC_NP ? DMC_NP : (int)idx;
        }
        if (!have) { *d0 = tau[j]; have = 1; }
        acc += (int64_t)tau[j] * ((int64_t)DMC_PREFIX[i1] - (int64_t)DMC_PREFIX[i0]);
        i0 = i1;
        if (i1 == DMC_NP) break;
    }
    return rsh(acc, SH_P_TAU);
}

static int32_t step(int32_t speed_q, int32_t current_q, int64_t dist) {
    const int w = DMC_OMEGA_INDEX;
    int32_t omega = sat32(rsh((int64_t)speed_q * DMC_GEAR_Q, 16));
    int32_t d0 = 0, wb0, wb1, u, lo, hi, umin;
    int64_t pv, ux, uw, freew, x0, x1;
    bias[w] = sat32(bias[w] + rsh((int64_t)DMC_BIAS_Q * sat32((int64_t)omega - x[w] - bias[w]), 16));
    if (w == 0) {
        bias[1] = sat32(bias[1] + rsh((int64_t)DMC_BIAS_Q * sat32((int64_t)current_q - x[1] - bias[1]), 16));
    }
    pv = preview(dist, &d0);
    wb0 = sat32((int64_t)ref[0] - bias[0]);
    wb1 = sat32((int64_t)ref[1] - bias[1]);
    ux = rsh((int64_t)DMC_KX[0] * x[0] + (int64_t)DMC_KX[1] * x[1], DMC_SH_KX);
    uw = rsh((int64_t)DMC_KW[0] * wb0 + (int64_t)DMC_KW[1] * wb1, DMC_SH_KW);
    u = sat32(ux + uw + pv);
    freew = sat32(rsh((int64_t)DMC_A[w][0] * x[0] + (int64_t)DMC_A[w][1] * x[1], DMC_SH_A)
                  + rsh((int64_t)DMC_E[w] * d0, SH_E_TAU) + bias[w]);
    umin = sat32(-rsh(freew * DMC_INV_B, DMC_SH_INV_B));
#ifdef DMC_MODEL_VOLTAGE
    lo = -vlim_q;
    hi = vlim_q;
#else
    {
        int64_t om = sat32((int64_t)x[1] + bias[1]);
        int64_t gv = rsh((int64_t)DMC_ILIM[0] * vlim_q, DMC_SH_ILIM);
        int64_t kw = rsh((int64_t)DMC_ILIM[1] * om, DMC_SH_ILIM);
        lo = sat32(-gv - kw);
        hi = sat32(gv - kw);
    }
#endif
    if (umin > lo) lo = umin;
    if (lo <= hi) u = u < lo ? lo : u > hi ? hi : u;
    else u = hi;
    x0 = rsh((int64_t)DMC_A[0][0] * x[0] + (int64_t)DMC_A[0][1] * x[1], DMC_SH_A)
       + rsh((int64_t)DMC_B[0] * u, DMC_SH_B) + rsh((int64_t)DMC_E[0] * d0, SH_E_TAU);
    x1 = rsh((int64_t)DMC_A[1][0] * x[0] + (int64_t)DMC_A[1][1] * x[1], DMC_SH_A)
       + rsh((int64_t)DMC_B[1] * u, DMC_SH_B) + rsh((int64_t)DMC_E[1] * d0, SH_E_TAU);
    x[0] = sat32(x0);
    x[1] = sat32(x1);
    return u;
}

int main(void) {
    long n, k, a, b, c;
    int j;
    if (scanf("%d", &nseg) != 1 || nseg < 1 || nseg > DMC_MAX_SEGMENTS) return 2;
    for (j = 0; j < nseg; j++) { if (scanf("%ld", &a) != 1) return 2; tau[j] = (int32_t)a; }
    for (j = 0; j < nseg - 1; j++) { if (scanf("%ld", &a) != 1) return 2; ends[j] = a; }
    if (scanf("%ld %ld %ld %ld", &a, &b, &c, &n) != 4) return 2;
    ref[0] = (int32_t)a; ref[1] = (int32_t)b; vlim_q = (int32_t)c; inv_step_q = (int32_t)n;
    if (scanf("%ld", &n) != 1) return 2;
    for (k = 0; k < n; k++) {
        if (scanf("%ld %ld %ld", &a, &b, &c) != 3) return 2;
        printf("%ld\n", (long)step((int32_t)a, (int32_t)b, (int64_t)c));
    }
    return 0;
}
