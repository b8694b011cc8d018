/* The safety supervisor of firmware/supervisor.py (`Supervisor.check`) in C99: compiled and run by
 * tests/test_supervisor.py, which compares the latched bits after every call with Python's.
 *
 * stdin:  overcurrent_adc overcurrent_periods stall_q stall_speed_q stall_periods runaway_q
 *         innov_p_limit_q innov_i_limit_q, then N, then per call: motor speed_q command_q adc
 *         innovation_p_q innovation_i_q.
 * stdout: the latched fault bits after each call. */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>

#define FAULT_OVERCURRENT 1
#define FAULT_STALL 2
#define FAULT_RUNAWAY 4
#define FAULT_ESTIMATOR 8
#define INNOVATION_SHIFT 6

static int64_t oc_adc, oc_periods, stall_q, stall_speed_q, stall_periods, runaway_q, ip_lim, ii_lim;
static int64_t oc_run[2], stall_run[2], stall_travel[2], innov_p[2], innov_i[2];
static int faults;

static int64_t abs64(int64_t v) { return v < 0 ? -v : v; }

static int check(int m, int64_t speed, int64_t command, int64_t adc, int64_t ep, int64_t ei) {
    int bits = 0;
    if (oc_adc > 0) {
        oc_run[m] = adc >= oc_adc ? oc_run[m] + 1 : 0;
        if (oc_run[m] >= oc_periods) bits |= FAULT_OVERCURRENT;
    }
    if (stall_q > 0) {
        if (abs64(command) >= stall_q) {
            stall_run[m] += 1;
            stall_travel[m] += speed;
            if (stall_run[m] >= stall_periods) {
                if (abs64(stall_travel[m]) <= stall_speed_q * stall_periods) bits |= FAULT_STALL;
                stall_run[m] = stall_travel[m] = 0;
            }
        } else {
            stall_run[m] = stall_travel[m] = 0;
        }
    }
    if (runaway_q > 0 && abs64(speed) > runaway_q) bits |= FAULT_RUNAWAY;
    innov_p[m] += (abs64(ep) - innov_p[m]) / (1 << INNOVATION_SHIFT);   /* C99: truncates to zero */
    innov_i[m] += (abs64(ei) - innov_i[m]) / (1 << INNOVATION_SHIFT);
    if ((ip_lim > 0 && innov_p[m] > ip_lim) || (ii_lim > 0 && innov_i[m] > ii_lim)) bits |= FAULT_ESTIMATOR;
    faults |= bits;
    return faults;
}

int main(void) {
    long long v[8], n, i;
    for (i = 0; i < 8; i++) if (scanf("%lld", &v[i]) != 1) return 2;
    oc_adc = v[0]; oc_periods = v[1]; stall_q = v[2]; stall_speed_q = v[3];
    stall_periods = v[4]; runaway_q = v[5]; ip_lim = v[6]; ii_lim = v[7];
    if (scanf("%lld", &n) != 1) return 2;
    for (i = 0; i < n; i++) {
        long long m, s, c, a, ep, ei;
        if (scanf("%lld %lld %lld %lld %lld %lld", &m, &s, &c, &a, &ep, &ei) != 6) return 3;
        printf("%d\n", check((int)m, s, c, a, ep, ei));
    }
    return 0;
}
