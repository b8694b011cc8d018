/* The safety supervisor of firmware/supervisor.py (`Supervisor.check`) in C99, with the board's
 * int32 state (int64 only where a sum needs it): compiled and run by tests/test_supervisor.py,
 * which compares every call's latched bits and the motor's running innovation means with
 * Python's.
 *
 * stdin:  overcurrent_adc overcurrent_periods command_limit_q stall_fraction_q stall_speed_q
 *         stall_periods runaway_q innov_p_limit_q innov_i_limit_q, then N, then per call: motor
 *         speed_q command_q adc innovation_p_q innovation_i_q periods.
 * stdout: per call, the latched fault bits and that motor's two innovation means (Q16). */
#include <stdint.h>
#include <stdio.h>

#define FAULT_OVERCURRENT 1
#define FAULT_STALL 2
#define FAULT_RUNAWAY 4
#define FAULT_ESTIMATOR 8
#define INNOVATION_SHIFT 6

static int32_t oc_adc, oc_periods, stall_q, stall_speed_q, stall_periods, runaway_q, ip_lim, ii_lim;
static int32_t oc_run[2], stall_run[2], innov_p[2], innov_i[2];
static int64_t stall_travel[2];
static int faults;

static int64_t abs64(int64_t v) { return v < 0 ? -v : v; }

static int check(int m, int32_t speed, int32_t command, int32_t adc, int32_t ep, int32_t ei, int32_t periods) {
    int bits = 0;
    if (oc_adc > 0) {
        oc_run[m] = adc >= oc_adc ? oc_run[m] + periods : 0;
        if (oc_run[m] >= oc_periods) bits |= FAULT_OVERCURRENT;
    }
    if (stall_q > 0) {
        if (abs64(command) >= stall_q) {
            stall_run[m] += periods;
            stall_travel[m] += (int64_t)speed * periods;
            if (stall_run[m] >= stall_periods) {
                if (abs64(stall_travel[m]) <= (int64_t)stall_speed_q * stall_periods) bits |= FAULT_STALL;
                stall_run[m] = 0;
                stall_travel[m] = 0;
            }
        } else {
            stall_run[m] = 0;
            stall_travel[m] = 0;
        }
    }
    if (runaway_q > 0 && abs64(speed) > runaway_q) bits |= FAULT_RUNAWAY;
    /* |e| of an int32 can be 2^31: the difference is formed in int64, C99's / truncates to zero */
    innov_p[m] += (int32_t)((abs64(ep) - innov_p[m]) / (1 << INNOVATION_SHIFT));
    innov_i[m] += (int32_t)((abs64(ei) - innov_i[m]) / (1 << INNOVATION_SHIFT));
    if ((ip_lim > 0 && innov_p[m] > ip_lim) || (ii_lim > 0 && innov_i[m] > ii_lim)) bits |= FAULT_ESTIMATOR;
    faults |= bits;
    return faults;
}

int main(void) {
    long v[9], n, i;
    for (i = 0; i < 9; i++) if (scanf("%ld", &v[i]) != 1) return 2;
    oc_adc = (int32_t)v[0]; oc_periods = (int32_t)v[1];
    stall_q = (int32_t)((int64_t)v[2] * v[3] / 65536);     /* the core's range times the fraction */
    stall_speed_q = (int32_t)v[4]; stall_periods = (int32_t)v[5]; runaway_q = (int32_t)v[6];
    ip_lim = (int32_t)v[7]; ii_lim = (int32_t)v[8];
    if (scanf("%ld", &n) != 1) return 2;
    for (i = 0; i < n; i++) {
        long m, s, c, a, ep, ei, p;
        if (scanf("%ld %ld %ld %ld %ld %ld %ld", &m, &s, &c, &a, &ep, &ei, &p) != 7) return 3;
        int f = check((int)m, (int32_t)s, (int32_t)c, (int32_t)a, (int32_t)ep, (int32_t)ei, (int32_t)p);
        printf("%d %d %d\n", f, innov_p[m], innov_i[m]);
    }
    return 0;
}
