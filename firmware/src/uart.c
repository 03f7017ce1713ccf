/* Polled driver of the CMSDK APB UART0: no interrupts, one byte at a time. */
#include "uart.h"
#include "regs.h"

static uint32_t rx_overruns;

void uart_init(void)
{
    UART_BAUDDIV(UART0_BASE) = 16u; /* the smallest divider the CMSDK UART accepts */
    UART_CTRL(UART0_BASE) = UART_CTRL_TXEN | UART_CTRL_RXEN;
}

uint8_t uart_getc(void)
{
    uint32_t state;
    while (!((state = UART_STATE(UART0_BASE)) & UART_STATE_RXFULL)) {
    }
    if (state & UART_STATE_RXOVR) {
        rx_overruns++;
        UART_STATE(UART0_BASE) = UART_STATE_RXOVR; /* write one to clear */
    }
    return (uint8_t)UART_DATA(UART0_BASE);
}

void uart_putc(uint8_t c)
{
    while (UART_STATE(UART0_BASE) & UART_STATE_TXFULL) {
    }
    UART_DATA(UART0_BASE) = c;
}

void uart_write(const uint8_t *buf, size_t n)
{
    for (size_t i = 0; i < n; i++) {
        uart_putc(buf[i]);
    }
}

uint32_t uart_rx_overruns(void)
{
    return rx_overruns;
}
