/* Main loop: receive a frame, act on it only if its CRC and header are valid, reply. */
#include <stdint.h>
#include <string.h>

#include "ekf.h"
#include "finite.h"
#include "node.h"
#include "protocol.h"
#include "semihost.h"
#include "stack.h"
#include "systick.h"
#include "uart.h"

#ifndef NN_FIXED
#define NN_FIXED 0
#endif

#ifdef BIG_STATIC_BUFFER
/* Test hook: a static buffer of BIG_STATIC_BUFFER bytes, to check that the linker enforces the RAM limit. */
static volatile uint8_t big_static_buffer[BIG_STATIC_BUFFER];
#endif

static proto_rx rx;
static uint8_t tx[PROTO_MAX_PAYLOAD + PROTO_OVERHEAD];
static uint16_t err_crc, err_header, err_seq, err_value;
static int ready;
static uint32_t expected_k;
static int have_last;
static uint8_t last_reply[LEN_STEP_REPLY];
static uint32_t last_send_ticks;

/* 1 if |v| <= STEP_Y_ABS_MAX, from the bits without a soft-float call: the magnitudes of IEEE floats order as
 * their bit patterns without the sign (NaN and infinity lie above any finite bound). */
static int y_in_range(float v)
{
    const float bound = STEP_Y_ABS_MAX;
    uint32_t bits, max;
    memcpy(&bits, &v, 4);
    memcpy(&max, &bound, 4);
    return (bits & 0x7FFFFFFFu) <= max;
}

static uint32_t send(uint8_t type, const uint8_t *payload, uint8_t len)
{
    const uint32_t t0 = systick_now();
    const size_t n = proto_encode(type, payload, len, tx);
    uart_write(tx, n);
    return systick_elapsed(t0, systick_now());
}

static void put_counters(uint8_t *p)
{
    put_u16(p, err_crc);
    put_u16(p + 2, err_header);
    put_u16(p + 4, err_seq);
    put_u16(p + 6, err_value);
}

static void nack(uint8_t reason, uint8_t type)
{
    uint8_t p[LEN_NACK];
    p[0] = reason;
    p[1] = type;
    put_counters(p + 2);
    (void)send(MSG_NACK, p, LEN_NACK);
}

static void send_stats(uint8_t type)
{
    uint8_t p[LEN_STATS_REPLY];
    put_counters(p);
    put_u32(p + 8, rx.sync_skipped);
    put_u32(p + 12, stack_high_water());
    put_u32(p + 16, stack_reserve());
    put_u32(p + 20, uart_rx_overruns());
    p[24] = (uint8_t)NN_FIXED;
    (void)send(type, p, LEN_STATS_REPLY);
}

static void handle_step(const uint8_t *payload, uint32_t t_frame0)
{
    const uint32_t k = get_u32(payload);
    const int control_now = (payload[4] & STEP_FLAG_CONTROL) != 0u;
    const float y[2] = {get_f32(payload + 5), get_f32(payload + 9)};
    if (!ready) {
        nack(NACK_NOT_READY, MSG_STEP);
        return;
    }
    if (have_last && k == get_u32(last_reply)) {
        last_reply[4] = STEP_STATUS_REPEAT;
        last_send_ticks = send(MSG_STEP_REPLY, last_reply, LEN_STEP_REPLY);
        return;
    }
    if (k != expected_k) {
        err_seq++;
        nack(NACK_SEQUENCE, MSG_STEP);
        return;
    }
    if (!f32_finite(y[0]) || !f32_finite(y[1])) {
        err_value++;
        nack(NACK_BAD_VALUE, MSG_STEP);
        return;
    }
    if (!y_in_range(y[0]) || !y_in_range(y[1])) {
        err_value++;
        nack(NACK_OUT_OF_RANGE, MSG_STEP);
        return;
    }
    node_out out;
    if (node_step(k, control_now, y, &out) != 0) {
        err_value++;
        nack(NACK_BAD_VALUE, MSG_STEP);
        return;
    }
    expected_k = k + 1u;
    uint8_t *p = last_reply;
    put_u32(p, k);
    p[4] = STEP_STATUS_OK;
    put_f32(p + 5, out.u);
    put_f32(p + 9, out.u_prev);
    for (int i = 0; i < EKF_NX; i++) {
        put_f32(p + 13 + 4 * i, out.x_hat[i]);
    }
    put_u32(p + 33, out.ticks_ekf);
    put_u32(p + 37, out.ticks_nn);
    put_counters(p + 45);
    /* Frame handling: this frame's once its last byte is decoded, plus the previous reply's transmission. */
    const uint32_t busy = systick_elapsed(t_frame0, systick_now()) - out.ticks_ekf - out.ticks_nn;
    put_u32(p + 41, busy + last_send_ticks);
    have_last = 1;
    last_send_ticks = send(MSG_STEP_REPLY, p, LEN_STEP_REPLY);
}

static void handle_frame(uint32_t t_frame0)
{
    switch (rx.type) {
    case MSG_STEP:
        handle_step(rx.payload, t_frame0);
        break;
    case MSG_RESET: {
        float x0[EKF_NX];
        for (int i = 0; i < EKF_NX; i++) {
            x0[i] = get_f32(rx.payload + 4 * i);
        }
        int ok = 1;
        for (int i = 0; i < EKF_NX; i++) {
            ok = ok && f32_finite(x0[i]);
        }
        if (!ok) {
            err_value++;
            nack(NACK_BAD_VALUE, MSG_RESET);
            break;
        }
        node_reset(x0);
        ready = 1;
        expected_k = 0u;
        have_last = 0;
        send_stats(MSG_RESET_ACK);
        break;
    }
    case MSG_STATS:
        send_stats(MSG_STATS_REPLY);
        break;
    case MSG_CALIB: {
        const uint32_t n = get_u32(rx.payload);
        const uint32_t t0 = systick_now();
        systick_calibration_loop(n);
        const uint32_t ticks = systick_elapsed(t0, systick_now());
        uint8_t p[LEN_CALIB_REPLY];
        put_u32(p, n);
        put_u32(p + 4, ticks);
        (void)send(MSG_CALIB_REPLY, p, LEN_CALIB_REPLY);
        break;
    }
    case MSG_SHUTDOWN:
        send_stats(MSG_STATS_REPLY);
        semihost_exit(0u);
    default:
        break;
    }
}

int main(void)
{
    uart_init();
    systick_init();
    proto_rx_init(&rx);
#ifdef BIG_STATIC_BUFFER
    big_static_buffer[0] = 1u;
#endif
    for (;;) {
        const uint8_t c = uart_getc();
        switch (proto_feed(&rx, c)) {
        case PROTO_NONE:
            break;
        case PROTO_FRAME:
            /* A frame's times count from here, once it is decoded, not from the core's wait for its bytes (under an
               emulator, the host's time): one restart a frame, as each costs the emulator a timer update. */
            systick_restart();
            handle_frame(systick_now());
            break;
        case PROTO_BAD_CRC:
            err_crc++;
            nack(NACK_BAD_CRC, rx.type);
            break;
        case PROTO_BAD_HEADER:
            err_header++;
            nack(NACK_BAD_HEADER, rx.type);
            break;
        }
    }
}
