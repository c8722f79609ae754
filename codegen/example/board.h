/* What the example needs from a Cortex-M board: a periodic sampling
 * interrupt.  board_cortex_m.c implements it with SysTick, which every
 * Cortex-M3/M4/M7 has; a real board would start its ADC from a timer and
 * call the handler from the conversion-complete interrupt instead. */
#ifndef BOARD_H
#define BOARD_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/** Call isr() every `cycles` processor clocks (at most 2^24) from SysTick. */
void board_start_sampling(uint32_t cycles, void (*isr)(void));

/** Stop the sampling interrupt. */
void board_stop_sampling(void);

#ifdef __cplusplus
}
#endif

#endif /* BOARD_H */
