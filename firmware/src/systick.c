#include "systick.h"
#include "regs.h"

void systick_init(void)
{
    SYST_CSR = 0u;
    SYST_RVR = 0x00FFFFFFu;
    SYST_CVR = 0u;
    SYST_CSR = SYST_CSR_ENABLE | SYST_CSR_CLKSOURCE; /* processor clock, no interrupt */
}

__attribute__((noinline)) void systick_calibration_loop(uint32_t n)
{
    if (n == 0u) {
        return;
    }
    __asm volatile("1: subs %0, %0, #1\n\t"
                   "bne 1b\n\t"
                   : "+r"(n)
                   :
                   : "cc");
}
