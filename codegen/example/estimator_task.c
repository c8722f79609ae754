/* See estimator_task.h.  The snapshot is published under a sequence count
 * (a seqlock): the writer makes the count odd, writes, makes it even; a
 * reader copies between two equal even readings, and copies again when the
 * ISR preempted it.  Every shared object is volatile, so the compiler keeps
 * the order of these accesses; a single-core Cortex-M needs no barrier
 * between an ISR and the code it preempts.  (With an RTOS on several cores,
 * use C11 atomics with acquire/release instead.) */
#include "estimator_task.h"

static msd_estimator_t est;         /* only the ISR touches it after init */
static int64_t samples;             /* likewise */

static volatile uint32_t seq;
static volatile int pub_status = MSD_NOT_READY;
static volatile msd_real pub_theta[MSD_N_PARAMS];
static volatile msd_real pub_rcond, pub_residual;
static volatile int64_t pub_samples, pub_dropped, pub_rejected;
static volatile uint32_t retries;   /* reads that had to copy again */

static void publish(int status)
{
    msd_real theta[MSD_N_PARAMS];
    int i, have = msd_estimator_parameters(&est, theta) != MSD_NOT_READY;

    seq = seq + 1u;                 /* odd: a write in progress */
    pub_status = status;
    for (i = 0; i < MSD_N_PARAMS && have; ++i) {
        pub_theta[i] = theta[i];
    }
    pub_rcond = msd_estimator_rcond(&est);
    pub_residual = msd_estimator_residual(&est);
    pub_samples = samples;
    pub_dropped = msd_estimator_dropped(&est);
    pub_rejected = msd_estimator_rejected(&est);
    seq = seq + 1u;                 /* even: consistent again */
}

int estimator_task_init(msd_real dt, msd_real window)
{
    int status = msd_estimator_init(&est, dt, window);
    if (status == MSD_OK) {
        samples = 0;
        publish(MSD_NOT_READY);
    }
    return status;
}

int estimator_task_sample(const msd_real y[MSD_N_DOF], const msd_real u[MSD_N_INPUTS])
{
    int status = msd_estimator_update(&est, y, u);
    samples += 1;
    publish(status);
    return status;
}

int estimator_task_skip(int64_t n)
{
    int status = msd_estimator_skip(&est, n);
    if (status != MSD_BAD_INPUT) {
        samples += n;
        publish(status);
    }
    return status;
}

void estimator_task_read(estimator_snapshot_t *out)
{
    uint32_t before, after;
    int i;

    do {
        before = seq;
        out->status = pub_status;
        for (i = 0; i < MSD_N_PARAMS; ++i) {
            out->theta[i] = pub_theta[i];
        }
        out->rcond = pub_rcond;
        out->residual = pub_residual;
        out->samples = pub_samples;
        out->dropped = pub_dropped;
        out->rejected = pub_rejected;
        after = seq;
        if ((before & 1u) != 0u || before != after) {
            retries = retries + 1u;     /* the ISR wrote meanwhile: copy again */
        }
    } while ((before & 1u) != 0u || before != after);
}

uint32_t estimator_task_retries(void)
{
    return retries;
}
