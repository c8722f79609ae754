/* A scripted stream through the estimator, for the tests of the gap policy,
 * the plausibility status, the subnormal flush and the 64-bit counters.
 *
 *   stream SCRIPT DT WINDOW HOLD [AT ADD]...
 *
 * SCRIPT: a binary file of doubles, per command 1 + N_DOF + N_INPUTS values:
 * an op, then a sample.  op 0: update with the sample; op -1: skip(n) with
 * n = the sample's first value (the rest is ignored); any other op: update
 * with NaN in y[0] (a dropped sample).  WINDOW 0 is one window.  Each pair
 * AT ADD adds ADD to the window's step count and to the sample count just
 * before command AT (a test-only jump of the 64-bit counters).
 *
 * Prints one line per command: "status steps samples dropped theta_1 ..
 * theta_p" (theta as hexadecimal floats when parameters() writes it), and a
 * last line "rejected N" (windows rejected, status MISMATCH), and
 * exits 0; 2 on bad arguments or a refused init ("init refused" on stderr). */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>

#include "msd_estimator.h"

#define MAX_JUMPS 8

int main(int argc, char **argv)
{
    static msd_estimator_t est;
    const int width = 1 + MSD_N_DOF + MSD_N_INPUTS;
    double row[1 + MSD_N_DOF + MSD_N_INPUTS];
    long long at[MAX_JUMPS], add[MAX_JUMPS];
    msd_real y[MSD_N_DOF], u[MSD_N_INPUTS], theta[MSD_N_PARAMS];
    int n_jumps = 0, i, j, status;
    long long k = 0;
    FILE *f;

    if (argc < 5 || (argc - 5) % 2 != 0 || (argc - 5) / 2 > MAX_JUMPS) {
        fprintf(stderr, "usage: stream SCRIPT DT WINDOW HOLD [AT ADD]...\n");
        return 2;
    }
    for (i = 5; i + 1 < argc; i += 2, ++n_jumps) {
        at[n_jumps] = atoll(argv[i]);
        add[n_jumps] = atoll(argv[i + 1]);
    }
    if (msd_estimator_init(&est, (msd_real)strtod(argv[2], NULL),
                           (msd_real)strtod(argv[3], NULL)) != MSD_OK) {
        fprintf(stderr, "init refused\n");
        return 2;
    }
    msd_estimator_set_hold(&est, atoi(argv[4]));
    f = fopen(argv[1], "rb");
    if (f == NULL) {
        fprintf(stderr, "stream: cannot read %s\n", argv[1]);
        return 2;
    }
    for (; fread(row, sizeof(double), (size_t)width, f) == (size_t)width; ++k) {
        for (j = 0; j < n_jumps; ++j) {
            if (at[j] == k) {
                est.steps += add[j];
                est.samples += add[j];
            }
        }
        for (i = 0; i < MSD_N_DOF; ++i) {
            y[i] = (msd_real)row[1 + i];
        }
        for (i = 0; i < MSD_N_INPUTS; ++i) {
            u[i] = (msd_real)row[1 + MSD_N_DOF + i];
        }
        if (row[0] == -1.0) {
            status = msd_estimator_skip(&est, (int64_t)row[1]);
        } else {
            if (row[0] != 0.0) {
                y[0] = (msd_real)NAN;
            }
            status = msd_estimator_update(&est, y, u);
        }
        printf("%d %lld %lld %lld", status, (long long)est.steps, (long long)est.samples,
               (long long)msd_estimator_dropped(&est));
        if (msd_estimator_parameters(&est, theta) == status
            && (status == MSD_OK || status == MSD_IMPLAUSIBLE || status == MSD_MISMATCH)) {
            for (i = 0; i < MSD_N_PARAMS; ++i) {
                printf(" %a", (double)theta[i]);
            }
        }
        printf("\n");
    }
    fclose(f);
    printf("rejected %lld\n", (long long)msd_estimator_rejected(&est));
    return 0;
}
