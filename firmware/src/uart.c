/* Driver of the CMSDK APB UART0, one byte at a time, no interrupt handler.
 *
 * Receiving sleeps instead of spinning: the RX interrupt is enabled in the UART and the NVIC but masked by
 * PRIMASK, so it is never taken; it only wakes WFI when a byte arrives. Under QEMU this stops the emulated
 * core from burning a host CPU while the host computes the plant step (on a small machine the spinning
 * core competed with the host process and QEMU's I/O thread and slowed every round trip). The RXFULL check
 * before each WFI makes a byte that arrives just before it harmless: its interrupt is then pending and WFI
 * returns at once. */
#include "uart.h"
#include "regs.h"

static uint32_t rx_overruns;

void uart_init(void)
{
    UART_BAUDDIV(UART0_BASE) = 16u; /* the smallest divider the CMSDK UART accepts */
    UART_CTRL(UART0_BASE) = UART_CTRL_TXEN | UART_CTRL_RXEN | UART_CTRL_RXINTEN;
    __asm volatile("cpsid i" ::: "memory"); /* interrupts wake WFI but are never taken */
    NVIC_ISER0 = 1u << UART0_RX_IRQ;
}

uint8_t uart_getc(void)
{
    uint32_t state;
    while (!((state = UART_STATE(UART0_BASE)) & UART_STATE_RXFULL)) {
        __asm volatile("wfi" ::: "memory");
    }
    if (state & UART_STATE_RXOVR) {
        rx_overruns++;
        UART_STATE(UART0_BASE) = UART_STATE_RXOVR; /* write one to clear */
    }
    const uint8_t c = (uint8_t)UART_DATA(UART0_BASE);
    UART_INTSTATUS(UART0_BASE) = UART_INT_RX; /* write one to clear (INTCLEAR) */
    NVIC_ICPR0 = 1u << UART0_RX_IRQ;
    return c;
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
