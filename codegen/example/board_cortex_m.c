/* A generic Cortex-M4F board for the example: the vector table, the reset
 * handler (.bss cleared, the FPU enabled, then main) and SysTick as the
 * sampling clock.  Only the memory map (the linker script) and the
 * semihosting call are QEMU's mps2-an386; a real board adds its clock and
 * ADC set-up and usually its vendor's start-up file instead. */
#include <stdint.h>
#include <stdlib.h>

#include "board.h"

extern uint32_t __bss_start__, __bss_end__, __stack;   /* from the linker script */
extern void initialise_monitor_handles(void);          /* newlib semihosting (QEMU) */
int main(void);
void Reset_Handler(void);
void Default_Handler(void);
void SysTick_Handler(void);

#define CPACR (*(volatile uint32_t *)0xE000ED88u)
#define SYST_CSR (*(volatile uint32_t *)0xE000E010u)
#define SYST_RVR (*(volatile uint32_t *)0xE000E014u)
#define SYST_CVR (*(volatile uint32_t *)0xE000E018u)

void Default_Handler(void)
{
    for (;;) {
    }
}

__attribute__((section(".isr_vector"), used))
static void (*const vectors[16])(void) = {
    (void (*)(void))(uintptr_t)&__stack, Reset_Handler, Default_Handler, Default_Handler,
    Default_Handler, Default_Handler, Default_Handler, 0, 0, 0, 0, Default_Handler,
    Default_Handler, 0, Default_Handler, SysTick_Handler,
};

static void (*volatile sampling_isr)(void);

void SysTick_Handler(void)
{
    void (*isr)(void) = sampling_isr;
    if (isr != 0) {
        isr();
    }
}

void board_start_sampling(uint32_t cycles, void (*isr)(void))
{
    sampling_isr = isr;
    SYST_RVR = cycles - 1u;
    SYST_CVR = 0u;
    SYST_CSR = 7u;                   /* processor clock, interrupt, enable */
}

void board_stop_sampling(void)
{
    SYST_CSR = 0u;
    sampling_isr = 0;
}

void Reset_Handler(void)
{
    uint32_t *p;
    for (p = &__bss_start__; p < &__bss_end__; ++p) {
        *p = 0;
    }
    CPACR |= 0xFu << 20;             /* CP10, CP11 full access: the FPU, before any float */
    __asm volatile("dsb\n\tisb");
    initialise_monitor_handles();
    exit(main());
}
