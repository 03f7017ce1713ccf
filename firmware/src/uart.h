/* The serial link: UART0, polled (uart.c), or with LINK=semihost the emulator's pipes (link_semihost.c). */
#ifndef UART_H
#define UART_H

#include <stddef.h>
#include <stdint.h>

void uart_init(void);
/* Blocks until a byte has arrived; returns it. */
uint8_t uart_getc(void);
void uart_putc(uint8_t c);
void uart_write(const uint8_t *buf, size_t n);
/* Number of receive overruns seen (hardware flag). */
uint32_t uart_rx_overruns(void);

#endif
