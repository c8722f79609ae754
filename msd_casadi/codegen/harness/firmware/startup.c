/* Minimal bare-metal start-up for the Cortex-M4F of QEMU's mps2-an386:
 * a 16-entry vector table, .bss cleared, FPU enabled through CPACR,
 * newlib semihosting (rdimon) for stdio and host files, an instruction
 * counter (run QEMU with -icount shift=0). */
#include <stdint.h>
#include <stdlib.h>

extern uint32_t __bss_start__, __bss_end__, __stack;
extern void initialise_monitor_handles(void);
int main(void);
unsigned long fw_counter(void);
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

/* Instruction counter.  Under QEMU with -icount shift=0 every instruction
 * advances virtual time by 1 ns; SysTick on the processor clock (25 MHz on
 * this board) then ticks once every 40 instructions.  The ratio is measured
 * at start-up on a loop of known length, so readings are in instructions,
 * to within one tick (averages over many calls are finer). */
static volatile unsigned long wraps;
static unsigned long insns_per_tick = 1;

void SysTick_Handler(void)
{
    wraps += 1;
}

static unsigned long ticks(void)
{
    unsigned long w1, w2, v;
    do {
        w1 = wraps;
        v = SYST_CVR;
        w2 = wraps;
    } while (w1 != w2);
    return w1 * 0x1000000UL + (0xFFFFFFUL - v);
}

unsigned long fw_counter(void)
{
    return ticks() * insns_per_tick;
}

static void calibrate(void)
{
    unsigned long t0, t1;
    register uint32_t n __asm("r0") = 1000000u;    /* 2 instructions per turn */
    t0 = ticks();
    __asm volatile("1: subs %0, %0, #1\n\tbne 1b" : "+r"(n));
    t1 = ticks();
    insns_per_tick = (2000000UL + (t1 - t0) / 2) / (t1 - t0);
}

void Reset_Handler(void)
{
    uint32_t *p;
    for (p = &__bss_start__; p < &__bss_end__; ++p) {
        *p = 0;
    }
    CPACR |= 0xFu << 20;             /* CP10, CP11 full access: the FPU */
    __asm volatile("dsb\n\tisb");
    SYST_RVR = 0xFFFFFFu;
    SYST_CVR = 0;
    SYST_CSR = 7u;                   /* processor clock, interrupt, enable */
    while (SYST_CVR == 0u) {         /* a written 0 reloads without a wrap */
    }
    calibrate();
    initialise_monitor_handles();
    exit(main());
}
