/* SysTick as a free-running 24-bit down-counter of processor clock ticks. */
#ifndef SYSTICK_H
#define SYSTICK_H

#include <stdint.h>

void systick_init(void);

#ifdef HOST_BUILD
static inline uint32_t systick_now(void)
{
    return 0u; /* host builds (tests) have no SysTick */
}
#else
static inline uint32_t systick_now(void)
{
    return *(volatile uint32_t *)0xE000E018u;
}
#endif

/* Restart the count: the counter reloads from here, so what is timed after it does not depend on how long the
   core waited before (an emulator's idle time is the host's). Nothing counts across a restart; main restarts it
   once a frame, after the frame's last byte. */
#ifdef HOST_BUILD
static inline void systick_restart(void)
{
}
#else
static inline void systick_restart(void)
{
    *(volatile uint32_t *)0xE000E018u = 0u; /* SYST_CVR: any write clears it; it reloads on the next tick */
}
#endif

/* Ticks from `start` to `end` (both from systick_now), valid below 2^24 ticks. */
static inline uint32_t systick_elapsed(uint32_t start, uint32_t end)
{
    return (start - end) & 0x00FFFFFFu;
}

/* Runs exactly 2 * n + a few instructions (subs/bne loop), for calibrating ticks per instruction. */
void systick_calibration_loop(uint32_t n);

#endif
