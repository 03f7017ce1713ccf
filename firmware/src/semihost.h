/* ARM semihosting: only what the firmware needs to end QEMU. */
#ifndef SEMIHOST_H
#define SEMIHOST_H

#include <stdint.h>

/* Ends the emulation with exit status `code` (0: success). Does not return. */
__attribute__((noreturn)) void semihost_exit(uint32_t code);

#endif
