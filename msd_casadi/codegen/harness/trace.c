/* Feed a raw sample file through the estimator and print the reported
 * estimate every K samples (and at the last sample), as hexadecimal floats.
 *
 *   trace SAMPLES K DT WINDOW
 *
 * SAMPLES: a binary file of doubles, N_DOF positions then N_INPUTS forces
 * per sample.  Output lines: "k status residual theta_1 .. theta_p".  Used by the
 * tests to measure the float module's error on long records, and by the
 * benchmarks to time the update. */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#include "msd_estimator.h"

static double now(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static void report(long k, int status, const msd_estimator_t *est)
{
    msd_real theta[MSD_N_PARAMS];
    int i;
    printf("%ld %d %a", k, status, (double)msd_estimator_residual(est));
    if (msd_estimator_parameters(est, theta) == MSD_OK) {
        for (i = 0; i < MSD_N_PARAMS; ++i) {
            printf(" %a", (double)theta[i]);
        }
    }
    printf("\n");
}

int main(int argc, char **argv)
{
    static msd_estimator_t est;
    const int width = MSD_N_DOF + MSD_N_INPUTS;
    FILE *f;
    long n = 0, cap = 1 << 16, k, every;
    int i, status = MSD_NOT_READY;
    double *data, *grown, t0, busy = 0.0;
    msd_real y[MSD_N_DOF], u[MSD_N_INPUTS];

    if (argc < 5) {
        fprintf(stderr, "usage: trace SAMPLES K DT WINDOW\n");
        return 2;
    }
    every = atol(argv[2]);
    if (every < 1 || msd_estimator_init(&est, (msd_real)strtod(argv[3], NULL),
                                        (msd_real)strtod(argv[4], NULL)) != MSD_OK) {
        fprintf(stderr, "trace: bad settings\n");
        return 2;
    }
    f = fopen(argv[1], "rb");
    data = malloc((size_t)cap * (size_t)width * sizeof(double));
    if (f == NULL || data == NULL) {
        fprintf(stderr, "trace: cannot read %s\n", argv[1]);
        return 2;
    }
    while (fread(data + n * width, sizeof(double), (size_t)width, f) == (size_t)width) {
        if (++n == cap) {
            cap *= 2;
            grown = realloc(data, (size_t)cap * (size_t)width * sizeof(double));
            if (grown == NULL) {
                return 2;
            }
            data = grown;
        }
    }
    fclose(f);
    /* timed in chunks between reports, so the printing is not counted */
    for (k = 0; k < n; ++k) {
        t0 = now();
        for (; k < n; ++k) {
            for (i = 0; i < MSD_N_DOF; ++i) {
                y[i] = (msd_real)data[k * width + i];
            }
            for (i = 0; i < MSD_N_INPUTS; ++i) {
                u[i] = (msd_real)data[k * width + MSD_N_DOF + i];
            }
            status = msd_estimator_update(&est, y, u);
            if (k % every == 0 || k == n - 1) {
                break;
            }
        }
        busy += now() - t0;
        report(k, status, &est);
    }
    free(data);
    fprintf(stderr, "samples %ld update_seconds %.6f per_sample_ns %.1f\n", n, busy,
            n ? 1e9 * busy / (double)n : 0.0);
    return 0;
}
