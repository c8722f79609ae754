/* The example's check: the package's test vectors (msd_casadi.codegen.
 * write_vectors) go through estimator_task_sample() as a sampling ISR would
 * deliver them, and after every sample the main loop's snapshot
 * (estimator_task_read) is compared with what the Python estimator reported.
 *
 *   example VECTORS TOLERANCE        (host)
 * On the firmware the vector file (read through semihosting) and the
 * tolerance are compiled in: -DEXAMPLE_VECTORS="path" -DEXAMPLE_TOLERANCE=1e-3.
 *
 * A double module must report Python's status at every sample and its
 * estimate to TOLERANCE.  A float module becomes ready at other samples than
 * the double Python estimator (its readiness floor is higher), so there only
 * the samples where both report an estimate from a well-conditioned solve
 * (rcond >= 1e-2) are compared, and the record must end with an estimate.
 * Prints one summary line; exits 0 when the check passes. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "estimator_task.h"

#define WELL_CONDITIONED 1e-2

static int read_real(FILE *f, double *out)
{
    char tok[64];
    if (fscanf(f, "%63s", tok) != 1) {
        return 0;
    }
    *out = strcmp(tok, "nan") == 0 ? (double)NAN : strtod(tok, NULL);
    return 1;
}

static int has_estimate(int status)
{
    return status == MSD_OK || status == MSD_IMPLAUSIBLE || status == MSD_MISMATCH;
}

static int check(const char *path, double tol)
{
    static estimator_snapshot_t snap;
    FILE *f = fopen(path, "r");
    long n_samples = 0, k, mismatches = 0, compared = 0;
    int n, m, p, hold, solve_every, i, expect = MSD_NOT_READY;
    double dt, window, min_rcond, v, worst = 0.0, ref[MSD_N_PARAMS];
    msd_real y[MSD_N_DOF], u[MSD_N_INPUTS];
    const int exact = !MSD_REAL_IS_FLOAT;

    if (f == NULL || fscanf(f, "msd-vectors 1 %ld %d %d %d", &n_samples, &n, &m, &p) != 4
        || n != MSD_N_DOF || m != MSD_N_INPUTS || p != MSD_N_PARAMS || !read_real(f, &dt)
        || !read_real(f, &window) || !read_real(f, &min_rcond)
        || fscanf(f, "%d %d", &hold, &solve_every) != 2 || hold != 1 || solve_every != 1
        || (msd_real)min_rcond != (msd_real)MSD_DEFAULT_MIN_RCOND) {
        fprintf(stderr, "example: %s is not a vector file of this module\n", path);
        return 2;
    }
    if (estimator_task_init((msd_real)dt, (msd_real)window) != MSD_OK) {
        fprintf(stderr, "example: the estimator refused dt %g window %g\n", dt, window);
        return 2;
    }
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
        estimator_task_sample(y, u);        /* the sampling ISR */
        estimator_task_read(&snap);         /* the main loop */
        if (snap.samples != k + 1) {
            fprintf(stderr, "example: snapshot of sample %ld at %ld\n", (long)snap.samples, k);
            return 1;
        }
        if (snap.status != expect) {
            mismatches += 1;
        }
        if (!has_estimate(snap.status) || !has_estimate(expect)
            || (!exact && (snap.status != expect || (double)snap.rcond < WELL_CONDITIONED))) {
            continue;
        }
        for (i = 0; i < p; ++i) {
            double d = fabs((double)snap.theta[i] - ref[i]) / fabs(ref[i]);
            if (!(d <= worst)) {
                worst = d;                  /* NaN: a failure */
            }
        }
        compared += 1;
    }
    fclose(f);
    printf("example samples %ld status_mismatches %ld compared %ld max_rel_err %.3e "
           "last_status %d sizeof_estimator %lu\n",
           n_samples, mismatches, compared, worst, snap.status,
           (unsigned long)sizeof(msd_estimator_t));
    if (exact) {
        return mismatches == 0 && compared > 0 && worst <= tol ? 0 : 1;
    }
    return compared > 0 && worst <= tol && has_estimate(snap.status) ? 0 : 1;

truncated:
    fprintf(stderr, "example: %s ends early at sample %ld\n", path, k);
    fclose(f);
    return 2;
}

#ifdef EXAMPLE_VECTORS
int main(void)
{
    int rc = check(EXAMPLE_VECTORS, EXAMPLE_TOLERANCE);
    printf("example exit %d\n", rc);
    return rc;
}
#else
int main(int argc, char **argv)
{
    if (argc != 3) {
        fprintf(stderr, "usage: example VECTORS TOLERANCE\n");
        return 2;
    }
    return check(argv[1], strtod(argv[2], NULL));
}
#endif
