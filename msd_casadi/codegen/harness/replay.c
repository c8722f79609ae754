/* Replay of vectors exported from Python (msd_casadi.codegen.write_vectors):
 * feeds every sample to msd_estimator_update() and compares the status and
 * the reported estimate with what the Python estimator produced.
 *
 *   replay VECTORS [TOLERANCE]
 *
 * Prints one summary line; exits 0 when every status matches and the
 * largest relative difference is within TOLERANCE (default 1e-12).  A
 * second line gives the largest relative difference over the samples whose
 * reported estimate is that of the last solve and that solve was well
 * conditioned (rcond >= REPLAY_WELL_RCOND): right after
 * readiness a float module's estimate carries its rounding amplified by
 * 1/rcond (up to ~1e6 at the default readiness threshold), so the overall
 * maximum says little about float; this one says how well it does once the
 * data determine the parameters.
 * Built for the host and, with MSD_COUNT_INSTRUCTIONS, for the Cortex-M
 * firmware under QEMU (file access through semihosting). */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "msd_estimator.h"

#ifdef MSD_COUNT_INSTRUCTIONS
unsigned long fw_counter(void);          /* provided by the firmware start-up */
#endif

#define REPLAY_WELL_RCOND 1e-2

static int read_real(FILE *f, double *out)
{
    char tok[64];
    if (fscanf(f, "%63s", tok) != 1) {
        return 0;
    }
    if (strcmp(tok, "nan") == 0) {
        *out = (double)NAN;
        return 1;
    }
    *out = strtod(tok, NULL);
    return 1;
}

int replay_run(const char *path, double tol);

int replay_run(const char *path, double tol)
{
    static msd_estimator_t est;
    FILE *f;
    long n_samples, k, mismatches = 0, compared = 0, well = 0;
    int n, m, p, hold, solve_every, i, status, expect, conditioned;
    double dt, window, min_rcond, worst = 0.0, worst_well = 0.0, v;
    msd_real y[MSD_N_DOF], u[MSD_N_INPUTS], theta[MSD_N_PARAMS];
    double ref[MSD_N_PARAMS];
#ifdef MSD_COUNT_INSTRUCTIONS
    unsigned long c0, used, most = 0, total = 0, counted = 0;
#endif

    f = fopen(path, "r");
    if (f == NULL) {
        fprintf(stderr, "replay: cannot open %s\n", path);
        return 2;
    }
    if (fscanf(f, "msd-vectors 1 %ld %d %d %d", &n_samples, &n, &m, &p) != 4
        || n != MSD_N_DOF || m != MSD_N_INPUTS || p != MSD_N_PARAMS) {
        fprintf(stderr, "replay: %s does not match this module's sizes\n", path);
        return 2;
    }
    if (!read_real(f, &dt) || !read_real(f, &window) || !read_real(f, &min_rcond)
        || fscanf(f, "%d %d", &hold, &solve_every) != 2) {
        fprintf(stderr, "replay: bad settings line\n");
        return 2;
    }
    if (msd_estimator_init(&est, (msd_real)dt, (msd_real)window) != MSD_OK
        || msd_estimator_set_min_rcond(&est, (msd_real)min_rcond) != MSD_OK) {
        fprintf(stderr, "replay: estimator refused the settings\n");
        return 2;
    }
    msd_estimator_set_hold(&est, hold);
    est.solve_every = solve_every;
    for (k = 0; k < n_samples; ++k) {
        for (i = 0; i < n; ++i) {
            if (!read_real(f, &v)) {
                goto truncated;
            }
            y[i] = (msd_real)v;
        }
        for (i = 0; i < m; ++i) {
            if (!read_real(f, &v)) {
                goto truncated;
            }
            u[i] = (msd_real)v;
        }
        if (fscanf(f, "%d", &expect) != 1) {
            goto truncated;
        }
        for (i = 0; i < p; ++i) {
            if (!read_real(f, &ref[i])) {
                goto truncated;
            }
        }
#ifdef MSD_COUNT_INSTRUCTIONS
        c0 = fw_counter();
#endif
        status = msd_estimator_update(&est, y, u);
#ifdef MSD_COUNT_INSTRUCTIONS
        used = fw_counter() - c0;
        if (k > 4) {            /* steady steps, not the window start */
            total += used;
            counted += 1;
            if (used > most) {
                most = used;
            }
        }
#endif
        if (status != expect) {
            mismatches += 1;
            continue;
        }
        if (status == MSD_OK || status == MSD_IMPLAUSIBLE) {
            if (msd_estimator_parameters(&est, theta) != status) {
                mismatches += 1;
                continue;
            }
            /* the reported estimate is the last solve's, and that was well conditioned */
            conditioned = (double)msd_estimator_rcond(&est) >= REPLAY_WELL_RCOND
                          && !(est.have_last && est.hold);
            for (i = 0; i < p; ++i) {
                double d = fabs((double)theta[i] - ref[i]) / fabs(ref[i]);
                if (!(d <= worst)) {
                    worst = d;          /* NaN propagates as failure */
                }
                if (conditioned && !(d <= worst_well)) {
                    worst_well = d;
                }
            }
            compared += 1;
            well += conditioned;
        }
    }
    fclose(f);
    printf("samples %ld compared %ld status_mismatches %ld max_rel_err %.3e\n",
           n_samples, compared, mismatches, worst);
    printf("well_conditioned %ld max_rel_err %.3e (rcond >= %g)\n", well, worst_well,
           REPLAY_WELL_RCOND);
#ifdef MSD_COUNT_INSTRUCTIONS
    printf("instructions_per_update mean %lu max %lu\n",
           counted ? total / counted : 0UL, most);
#endif
    return (mismatches == 0 && worst <= tol && compared > 0) ? 0 : 1;

truncated:
    fprintf(stderr, "replay: %s ends early at sample %ld\n", path, k);
    fclose(f);
    return 2;
}

#ifndef MSD_FIRMWARE
int main(int argc, char **argv)
{
    if (argc < 2) {
        fprintf(stderr, "usage: replay VECTORS [TOLERANCE]\n");
        return 2;
    }
    return replay_run(argv[1], argc > 2 ? strtod(argv[2], NULL) : 1e-12);
}
#endif
