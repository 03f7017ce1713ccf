/* Stack painting and high-water mark. */
#ifndef STACK_H
#define STACK_H

#include <stdint.h>

#define STACK_PAINT 0xDEADBEEFu

/* Fills the stack below the current stack pointer with STACK_PAINT (called once, from reset). */
void stack_paint(void);
/* Bytes of the stack reserve ever used (from the first overwritten paint word). */
uint32_t stack_high_water(void);
/* Size of the stack reserve in bytes (from the linker script). */
uint32_t stack_reserve(void);

#endif
