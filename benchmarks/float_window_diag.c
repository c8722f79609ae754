/* Per-sample diagnostics of the estimator's readiness, for
 * benchmarks/float_window_diag.py (not part of the generated module).
 *
 *   float_window_diag SCRIPT TRUTH OUT DT WINDOW HOLD
 *
 * SCRIPT: as harness/stream.c (op 0: update; op -1: skip(n)); TRUTH: the p
 * true parameters as doubles.  OUT receives one 24-byte record per command:
 * int32 steps, float32 rcond (last solve), float32 error of the window's own
 * ready estimate (max relative over the parameters; NaN if not ready),
 * float32 error of the held estimate (NaN if none), float32 error of the
 * reported estimate (NaN if none), uint8 status, uint8 argmax parameter of
 * the window's error, uint8 window_ready, uint8 have_last. */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "msd_estimator.h"

static float max_err(const msd_real *th, const double *truth, int *arg)
{
    double worst = 0.0;
    int i;
    for (i = 0; i < MSD_N_PARAMS; ++i) {
        double e = fabs((double)th[i] / truth[i] - 1.0);
        if (!(e <= worst)) {
            worst = e;
            if (arg) {
                *arg = i;
            }
        }
    }
    return (float)worst;
}

int main(int argc, char **argv)
{
    static msd_estimator_t est;
    const int width = 1 + MSD_N_DOF + MSD_N_INPUTS;
    double row[1 + MSD_N_DOF + MSD_N_INPUTS], truth[MSD_N_PARAMS];
    msd_real y[MSD_N_DOF], u[MSD_N_INPUTS], theta[MSD_N_PARAMS];
    unsigned char rec[24];
    FILE *f, *t, *o;
    int i, status;

    if (argc != 7) {
        fprintf(stderr, "usage: float_window_diag SCRIPT TRUTH OUT DT WINDOW HOLD\n");
        return 2;
    }
    t = fopen(argv[2], "rb");
    if (t == NULL || fread(truth, sizeof(double), MSD_N_PARAMS, t) != MSD_N_PARAMS) {
        return 2;
    }
    fclose(t);
    if (msd_estimator_init(&est, (msd_real)strtod(argv[4], NULL),
                           (msd_real)strtod(argv[5], NULL)) != MSD_OK) {
        fprintf(stderr, "init refused\n");
        return 2;
    }
    msd_estimator_set_hold(&est, atoi(argv[6]));
    f = fopen(argv[1], "rb");
    o = fopen(argv[3], "wb");
    if (f == NULL || o == NULL) {
        return 2;
    }
    while (fread(row, sizeof(double), (size_t)width, f) == (size_t)width) {
        int32_t steps;
        float rc, ew = NAN, el = NAN, er = NAN;
        int arg = 255;
        for (i = 0; i < MSD_N_DOF; ++i) {
            y[i] = (msd_real)row[1 + i];
        }
        for (i = 0; i < MSD_N_INPUTS; ++i) {
            u[i] = (msd_real)row[1 + MSD_N_DOF + i];
        }
        if (row[0] == -1.0) {
            status = msd_estimator_skip(&est, (int64_t)row[1]);
        } else {
            status = msd_estimator_update(&est, y, u);
        }
        steps = (int32_t)est.steps;
        rc = (float)est.rcond;
        if (est.window_ready) {
            ew = max_err(MSD_THETA_BUF(&est, est.tw), truth, &arg);
        }
        if (est.have_last) {
            el = max_err(est.theta_last, truth, NULL);
        }
        if (msd_estimator_parameters(&est, theta) == status && status == MSD_OK) {
            er = max_err(theta, truth, NULL);
        }
        memcpy(rec, &steps, 4);
        memcpy(rec + 4, &rc, 4);
        memcpy(rec + 8, &ew, 4);
        memcpy(rec + 12, &el, 4);
        memcpy(rec + 16, &er, 4);
        rec[20] = (unsigned char)status;
        rec[21] = (unsigned char)arg;
        rec[22] = (unsigned char)est.window_ready;
        rec[23] = (unsigned char)est.have_last;
        fwrite(rec, 1, sizeof rec, o);
    }
    fclose(f);
    fclose(o);
    return 0;
}
