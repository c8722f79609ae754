/* Integration layer between a sampling interrupt and the rest of a firmware:
 * the estimator is updated in the interrupt that delivers the samples, and
 * any lower-priority context (the main loop, an RTOS task) reads a
 * consistent snapshot of the estimate without disabling interrupts.
 *
 * One writer (the sampling ISR), any number of readers that the writer can
 * preempt but that do not preempt it.  Board-independent C99 (and C++). */
#ifndef ESTIMATOR_TASK_H
#define ESTIMATOR_TASK_H

#include <stdint.h>

#include "msd_estimator.h"

#ifdef __cplusplus
extern "C" {
#endif

/** What the readers see: the status and estimate after one sample. */
typedef struct {
    int status;                     /* MSD_OK, MSD_NOT_READY, MSD_IMPLAUSIBLE, MSD_MISMATCH */
    msd_real theta[MSD_N_PARAMS];   /* valid unless status == MSD_NOT_READY */
    msd_real rcond, residual;
    int64_t samples;                /* samples given to estimator_task_sample() */
    int64_t dropped, rejected;      /* msd_estimator_dropped(), msd_estimator_rejected() */
} estimator_snapshot_t;

/** Before the sampling interrupt is enabled (again: a fresh start, the
 *  snapshot NOT_READY at sample 0).  MSD_OK or MSD_BAD_INPUT. */
int estimator_task_init(msd_real dt, msd_real window);

/** From the sampling ISR, once per sample; a NaN in y or u marks a lost
 *  sample.  Returns the estimator's status. */
int estimator_task_sample(const msd_real y[MSD_N_DOF], const msd_real u[MSD_N_INPUTS]);

/** From the sampling ISR: n samples lost (an ADC overrun, a bus error). */
int estimator_task_skip(int64_t n);

/** From any context the ISR preempts: the latest snapshot. */
void estimator_task_read(estimator_snapshot_t *out);

/** Reads that copied again because the ISR published meanwhile (a diagnostic). */
uint32_t estimator_task_retries(void);

#ifdef __cplusplus
}
#endif

#endif /* ESTIMATOR_TASK_H */
