/* The example on a board, with a real sampling interrupt: SysTick
 * (board_cortex_m.c) delivers the samples of a record to
 * estimator_task_sample() while the main loop reads snapshots with
 * estimator_task_read() as fast as it can, so that the interrupt lands
 * inside reads.  Every snapshot read must be exactly (bit for bit) what the
 * same samples gave without an interrupt, read right after each sample.
 *
 * The record comes from a vector file of msd_casadi.codegen.write_vectors
 * (-DEXAMPLE_VECTORS, read through semihosting before sampling starts);
 * -DEXAMPLE_PERIOD is the sampling period in processor clocks.  Prints one
 * summary line; exits 0 when no snapshot differs, the record was seen to
 * its end with an estimate, and some reads had to copy again. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "board.h"
#include "estimator_task.h"

#ifndef EXAMPLE_VECTORS
#error "define EXAMPLE_VECTORS, the vector file's path on the host"
#endif
#ifndef EXAMPLE_PERIOD
#define EXAMPLE_PERIOD 250u     /* QEMU: SysTick at 25 MHz, 1 instruction per ns: 10,000 */
#endif
#define MAX_SAMPLES 10001

static msd_real Y[MAX_SAMPLES][MSD_N_DOF], U[MAX_SAMPLES][MSD_N_INPUTS];
static estimator_snapshot_t expected[MAX_SAMPLES + 1];  /* [k]: after k samples */
static long n_samples;
static volatile long next;                               /* written by the ISR only */
static double dt, window;

static int read_value(FILE *f, double *out)
{
    char tok[64];
    if (fscanf(f, "%63s", tok) != 1) {
        return 0;
    }
    *out = strcmp(tok, "nan") == 0 ? (double)NAN : strtod(tok, NULL);
    return 1;
}

static int load(const char *path)
{
    FILE *f = fopen(path, "r");
    int n, m, p, hold, solve_every, i;
    long k;
    double v, min_rcond;

    if (f == NULL || fscanf(f, "msd-vectors 1 %ld %d %d %d", &n_samples, &n, &m, &p) != 4
        || n != MSD_N_DOF || m != MSD_N_INPUTS || p != MSD_N_PARAMS
        || n_samples > MAX_SAMPLES || !read_value(f, &dt) || !read_value(f, &window)
        || !read_value(f, &min_rcond) || fscanf(f, "%d %d", &hold, &solve_every) != 2) {
        return 0;
    }
    for (k = 0; k < n_samples; ++k) {
        for (i = 0; i < n + m; ++i) {
            if (!read_value(f, &v)) {
                return 0;
            }
            if (i < n) {
                Y[k][i] = (msd_real)v;
            } else {
                U[k][i - n] = (msd_real)v;
            }
        }
        for (i = 0; i < 1 + p; ++i) {   /* Python's status and estimate: not used here */
            if (!read_value(f, &v)) {
                return 0;
            }
        }
    }
    fclose(f);
    return 1;
}

/* the same snapshot, bit for bit (theta only when there is an estimate: a
   snapshot that is not ready keeps whatever theta it held before) */
static int same(const estimator_snapshot_t *a, const estimator_snapshot_t *b)
{
    return a->status == b->status && a->samples == b->samples && a->dropped == b->dropped
           && a->rejected == b->rejected && memcmp(&a->rcond, &b->rcond, sizeof a->rcond) == 0
           && memcmp(&a->residual, &b->residual, sizeof a->residual) == 0
           && (a->status == MSD_NOT_READY
               || memcmp(a->theta, b->theta, sizeof a->theta) == 0);
}

static void sample_isr(void)
{
    long k = next;
    if (k < n_samples) {
        estimator_task_sample(Y[k], U[k]);
        next = k + 1;
    }
}

int main(void)
{
    static estimator_snapshot_t s;
    long k, reads = 0, differ = 0, seen = 0, last = -1;
    uint32_t retries;

    if (!load(EXAMPLE_VECTORS)
        || estimator_task_init((msd_real)dt, (msd_real)window) != MSD_OK) {
        printf("board: cannot use %s\n", EXAMPLE_VECTORS);
        return 2;
    }
    /* without an interrupt: the snapshot after each sample */
    estimator_task_read(&expected[0]);
    for (k = 0; k < n_samples; ++k) {
        estimator_task_sample(Y[k], U[k]);
        estimator_task_read(&expected[k + 1]);
    }
    /* again, the samples from the interrupt, the main loop reading meanwhile */
    estimator_task_init((msd_real)dt, (msd_real)window);
    retries = estimator_task_retries();
    board_start_sampling(EXAMPLE_PERIOD, sample_isr);
    do {
        estimator_task_read(&s);
        reads += 1;
        if (s.samples < 0 || s.samples > n_samples || !same(&s, &expected[s.samples])) {
            differ += 1;
        }
        if (s.samples != last) {
            seen += 1;
            last = (long)s.samples;
        }
    } while (s.samples < n_samples);
    board_stop_sampling();
    retries = estimator_task_retries() - retries;
    printf("board samples %ld reads %ld seen %ld retries %lu differ %ld last_status %d\n",
           n_samples, reads, seen, (unsigned long)retries, differ, s.status);
    return differ == 0 && retries > 0 && s.status == MSD_OK ? 0 : 1;
}
