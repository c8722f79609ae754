/* Replays the calls of the efficient method's IV stage recorded from Python
 * (tests/test_iv_c.py, benchmarks/fw_size.py) and prints what the C stage
 * returns.
 *
 * Input lines: "I dt window_steps"; "B continuous has_held held[p] y[n] u[m]";
 * "F y[n] u[m]"; "C".  Output: per "C" a line "C ret alpha theta[p]" (%.17g),
 * and at the end "E steps_taken shortened".  On the host the input is stdin;
 * built with MSD_FIRMWARE it is the host file MSD_VECTORS (semihosting), and
 * with MSD_COUNT_INSTRUCTIONS the instructions of each kind of call are
 * counted: "iv_instructions feed mean M max X begin max B close max C". */
#include <stdio.h>
#include <stdlib.h>

#include "msd_iv.h"

#define NP MSD_N_PARAMS
#define ND MSD_N_DOF
#define NI MSD_N_INPUTS

#ifdef MSD_COUNT_INSTRUCTIONS
unsigned long fw_counter(void); /* provided by the firmware start-up */
#define COUNT_START() unsigned long c0_ = fw_counter()
#define COUNT_END(total, most, n)                      \
    do {                                               \
        unsigned long used_ = fw_counter() - c0_;      \
        total += used_;                                \
        n += 1;                                        \
        if (used_ > most) most = used_;                \
    } while (0)
#else
#define COUNT_START() (void)0
#define COUNT_END(total, most, n) (void)0
#endif

/* one number (tokens and strtod: newlib-nano's scanf reads no floating point) */
static int read_double(FILE *in, double *v) {
    char tok[64], *end;
    if (fscanf(in, "%63s", tok) != 1) return -1;
    *v = strtod(tok, &end);
    return *end == 0 ? 0 : -1;
}

static int read_reals(FILE *in, msd_real *x, int n) {
    int i;
    for (i = 0; i < n; i++) {
        double v;
        if (read_double(in, &v)) return -1;
        x[i] = (msd_real)v;
    }
    return 0;
}

static int run(FILE *in) {
    static msd_iv_t iv;
    msd_real held[NP], y[ND], u[NI], theta[NP];
    char op[2];
    unsigned long ft = 0, fm = 0, fn = 0, bt = 0, bm = 0, bn = 0, ct = 0, cm = 0, cn = 0;
    while (fscanf(in, "%1s", op) == 1) {
        if (op[0] == 'I') {
            double dt, W; /* (newlib-nano reads no long long) */
            if (read_double(in, &dt) || read_double(in, &W) ||
                msd_iv_init(&iv, (msd_real)dt, (int64_t)W) != 0)
                return 2;
        } else if (op[0] == 'B') {
            int cont, has;
            if (fscanf(in, "%d %d", &cont, &has) != 2) return 3;
            if (read_reals(in, held, NP) || read_reals(in, y, ND) || read_reals(in, u, NI)) return 3;
            {
                COUNT_START();
                msd_iv_begin(&iv, y, u, has ? held : NULL, cont);
                COUNT_END(bt, bm, bn);
            }
        } else if (op[0] == 'F') {
            if (read_reals(in, y, ND) || read_reals(in, u, NI)) return 4;
            {
                COUNT_START();
                msd_iv_feed(&iv, y, u);
                COUNT_END(ft, fm, fn);
            }
        } else if (op[0] == 'C') {
            int i, ret;
            {
                COUNT_START();
                ret = msd_iv_close(&iv, theta);
                COUNT_END(ct, cm, cn);
            }
            printf("C %d %.17g", ret, (double)iv.alpha);
            for (i = 0; i < NP; i++) printf(" %.17g", ret ? (double)theta[i] : 0.0);
            printf("\n");
        } else {
            return 5;
        }
    }
    printf("E %ld %ld\n", (long)iv.steps_taken, (long)iv.shortened);
#ifdef MSD_COUNT_INSTRUCTIONS
    printf("iv_instructions feed mean %lu max %lu begin max %lu close max %lu sizeof %lu\n",
           fn ? ft / fn : 0, fm, bm, cm, (unsigned long)sizeof(msd_iv_t));
#endif
    (void)ft; (void)fm; (void)fn; (void)bt; (void)bm; (void)bn; (void)ct; (void)cm; (void)cn;
    return 0;
}

int main(void) {
#ifdef MSD_FIRMWARE
    FILE *in = fopen(MSD_VECTORS, "r");
    int rc;
    if (in == NULL) return 9;
    rc = run(in);
    fclose(in);
    printf("iv firmware exit %d\n", rc);
    return rc;
#else
    return run(stdin);
#endif
}
