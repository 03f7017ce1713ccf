#include "stack.h"

extern uint32_t _stack_bottom; /* linker script: lowest word of the stack reserve */
extern uint32_t _estack;       /* linker script: initial stack pointer */

void stack_paint(void)
{
    uint32_t *sp;
    __asm volatile("mov %0, sp" : "=r"(sp));
    for (uint32_t *p = &_stack_bottom; p < sp - 8; p++) {
        *p = STACK_PAINT;
    }
}

uint32_t stack_high_water(void)
{
    const uint32_t *p = &_stack_bottom;
    while (p < &_estack && *p == STACK_PAINT) {
        p++;
    }
    return (uint32_t)((const uint8_t *)&_estack - (const uint8_t *)p);
}

uint32_t stack_reserve(void)
{
    return (uint32_t)((const uint8_t *)&_estack - (const uint8_t *)&_stack_bottom);
}
