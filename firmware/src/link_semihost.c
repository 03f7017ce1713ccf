/* The serial link over ARM semihosting instead of UART0: the build with LINK=semihost, for the emulator only.
 *
 * Under QEMU every byte through the CMSDK UART is a round trip between QEMU's I/O thread and its CPU thread (the
 * UART holds one received byte). This link reads and writes two named pipes in QEMU's working directory
 * (towkite.embedded.qemu creates them): SYS_READ takes what the host has written, up to a buffer, and SYS_WRITE
 * sends a frame in one piece, so a frame costs one host system call instead of one per byte. The bytes and the
 * frames are the UART link's, and the EKF and the network are the same code, so the replies carry the same numbers.
 * On a chip without a debugger a semihosting call faults: real hardware runs uart.c. */
#include "semihost.h"
#include "uart.h"

#define SYS_OPEN 0x01u
#define SYS_WRITE 0x05u
#define SYS_READ 0x06u
#define MODE_RB 1u /* fopen mode "rb" */
#define MODE_WB 5u /* fopen mode "wb" */
/* Exit statuses the host reports (towkite.embedded.qemu SEMIHOST_EXIT_NO_PIPES). */
#define EXIT_NO_PIPES 2u
#define EXIT_LINK_CLOSED 3u

static const char host_to_target[] = "h2t";
static const char target_to_host[] = "t2h";
static int32_t fd_in = -1, fd_out = -1;
static uint8_t rx_buf[2u * 64u];
static uint32_t rx_len, rx_pos;

/* Semihosting operation `op` with its parameter block; returns what the host put in r0. (semihost_exit in
 * semihost.c makes the same trap; it keeps its own copy so that the UART images are unchanged by this link.) */
static int32_t semihost_call(uint32_t op, uint32_t *block)
{
    register uint32_t r0 __asm("r0") = op;
    register uint32_t *r1 __asm("r1") = block;
    __asm volatile("bkpt 0xAB" : "+r"(r0) : "r"(r1) : "memory");
    return (int32_t)r0;
}

static int32_t open_pipe(const char *name, uint32_t len, uint32_t mode)
{
    uint32_t block[3] = {(uint32_t)name, mode, len};
    const int32_t fd = semihost_call(SYS_OPEN, block);
    if (fd < 0) {
        semihost_exit(EXIT_NO_PIPES);
    }
    return fd;
}

/* The write end first: it waits only for the read end the host opens right after starting QEMU. The host's write
 * end opens once the firmware waits in its read open, so when the host can send, the firmware can answer. */
void uart_init(void)
{
    fd_out = open_pipe(target_to_host, sizeof target_to_host - 1u, MODE_WB);
    fd_in = open_pipe(host_to_target, sizeof host_to_target - 1u, MODE_RB);
}

uint8_t uart_getc(void)
{
    if (rx_pos == rx_len) {
        uint32_t block[3] = {(uint32_t)fd_in, (uint32_t)rx_buf, sizeof rx_buf};
        const int32_t not_read = semihost_call(SYS_READ, block); /* blocks until the host writes */
        if (not_read < 0 || (uint32_t)not_read >= sizeof rx_buf) {
            semihost_exit(EXIT_LINK_CLOSED); /* end of file: the host closed its end */
        }
        rx_len = sizeof rx_buf - (uint32_t)not_read;
        rx_pos = 0u;
    }
    return rx_buf[rx_pos++];
}

void uart_putc(uint8_t c)
{
    uart_write(&c, 1u);
}

void uart_write(const uint8_t *buf, size_t n)
{
    uint32_t block[3] = {(uint32_t)fd_out, (uint32_t)buf, (uint32_t)n};
    if (semihost_call(SYS_WRITE, block) != 0) {
        semihost_exit(EXIT_LINK_CLOSED);
    }
}

uint32_t uart_rx_overruns(void)
{
    return 0u; /* a pipe does not overrun */
}
