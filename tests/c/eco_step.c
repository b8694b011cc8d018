/* The eco step of firmware/eco.py (`Eco.update`, one motor) in C99, driven by a generated eco
 * table header: compiled by tests/test_eco.py with -DECO_HEADER="path/to/table.h".
 *
 * stdin:  NSTEPS, then per step the distance in encoder counts.
 * stdout: one setpoint (Q16 V) per step.
 * Products are formed in int64 and shifted arithmetically with rounding, as the Python does
 * (gcc's >> on a negative int64 floors like Python's). */
#include <stdint.h>
#include <stdio.h>
#include ECO_HEADER

#define K_MAX (INT32_MAX >> ECO_T_FRAC)

static int32_t k;   /* periods since the start */

static int64_t rsh(int64_t v, int s) { return s > 0 ? (v + ((int64_t)1 << (s - 1))) >> s : v; }

static int32_t sat32(int64_t v) {
    return v > INT32_MAX ? INT32_MAX : v < INT32_MIN ? INT32_MIN : (int32_t)v;
}

static int32_t lerp(const int32_t *a, int64_t i, int64_t f) {
    return (int32_t)(a[i] + rsh(((int64_t)a[i + 1] - a[i]) * f, ECO_NODE_SHIFT));
}

static int32_t step(int64_t d) {
    int32_t now = k, v, g, lo, u;
    int64_t i, f, t_star, late;
    if (k < K_MAX) k++;
    if (d >= ECO_FINISH_COUNTS) return 0;
    if (d < 0) d = 0;
    i = d >> ECO_NODE_SHIFT;
    f = d - (i << ECO_NODE_SHIFT);
    v = lerp(ECO_VOLTS, i, f);
    t_star = ECO_T[i] + rsh(((int64_t)ECO_T[i + 1] - ECO_T[i]) * f, ECO_NODE_SHIFT);
    g = lerp(ECO_GAIN, i, f);
    late = sat32(((int64_t)now << ECO_T_FRAC) - t_star);
    u = sat32(v + rsh((int64_t)g * late, ECO_T_FRAC));
    lo = v < 0 ? v : 0;
    return u < lo ? lo : u > ECO_VLIM_Q ? ECO_VLIM_Q : u;
}

int main(void) {
    long n, j;
    long long d;
    if (scanf("%ld", &n) != 1) return 1;
    for (j = 0; j < n; j++) {
        if (scanf("%lld", &d) != 1) return 1;
        printf("%ld\n", (long)step((int64_t)d));
    }
    return 0;
}
