/* Replays the calls of the efficient method's IV stage recorded from Python
 * (tests/test_iv_c.py) and prints what the C stage returns.
 *
 * Input lines: "I dt window_steps"; "B continuous has_held held[p] y[n] u[m]";
 * "F y[n] u[m]"; "C".  Output: per "C" a line "C ret alpha theta[p]" (%.17g),
 * and at the end "E steps_taken shortened".
 * Build: cc -std=c99 iv_replay.c <prefix>_iv.c -I<module> -DIV_PREFIX=... */
#include <stdio.h>
#include <stdlib.h>

#include "msd_iv.h"

#define NP MSD_N_PARAMS
#define ND MSD_N_DOF
#define NI MSD_N_INPUTS

static int read_reals(msd_real *x, int n) {
    int i;
    for (i = 0; i < n; i++) {
        double v;
        if (scanf("%lf", &v) != 1) return -1;
        x[i] = (msd_real)v;
    }
    return 0;
}

int main(void) {
    static msd_iv_t iv;
    msd_real held[NP], y[ND], u[NI], theta[NP];
    char op[2];
    while (scanf("%1s", op) == 1) {
        if (op[0] == 'I') {
            double dt;
            long long W;
            if (scanf("%lf %lld", &dt, &W) != 2 || msd_iv_init(&iv, (msd_real)dt, W) != 0) return 2;
        } else if (op[0] == 'B') {
            int cont, has;
            if (scanf("%d %d", &cont, &has) != 2) return 3;
            if (read_reals(held, NP) || read_reals(y, ND) || read_reals(u, NI)) return 3;
            msd_iv_begin(&iv, y, u, has ? held : NULL, cont);
        } else if (op[0] == 'F') {
            if (read_reals(y, ND) || read_reals(u, NI)) return 4;
            msd_iv_feed(&iv, y, u);
        } else if (op[0] == 'C') {
            int i, ret = msd_iv_close(&iv, theta);
            printf("C %d %.17g", ret, (double)iv.alpha);
            for (i = 0; i < NP; i++) printf(" %.17g", ret ? (double)theta[i] : 0.0);
            printf("\n");
        } else {
            return 5;
        }
    }
    printf("E %lld %lld\n", (long long)iv.steps_taken, (long long)iv.shortened);
    return 0;
}
