/* The host link's wire protocol, C side. Frames: SYNC0 SYNC1 type len payload[len] crc16_lo crc16_hi, the
 * CRC-16/CCITT-FALSE over type, len and payload; integers and floats little endian, payloads packed.
 * towkite.embedded.protocol is the definition; tests/test_hil_framing.py checks every constant and payload
 * layout of this header against it. A layout reads "payload: type name[count], ...", a name without a type
 * having the type of the name before it. */
#ifndef PROTOCOL_H
#define PROTOCOL_H

#include <stddef.h>
#include <stdint.h>

#define PROTO_SYNC0 0xA5u
#define PROTO_SYNC1 0x5Au
#define PROTO_MAX_PAYLOAD 64u
#define PROTO_OVERHEAD 6u

/* host -> target */
#define MSG_STEP 0x01u     /* one estimator step, the controller too if flags has STEP_FLAG_CONTROL */
#define MSG_RESET 0x02u    /* start a run from x0 */
#define MSG_SHUTDOWN 0x03u /* empty: the target ends QEMU through semihosting */
#define MSG_STATS 0x04u    /* empty */
#define MSG_CALIB 0x05u    /* run a 2n-instruction loop and report its ticks */
/* target -> host */
#define MSG_STEP_REPLY 0x81u
#define MSG_RESET_ACK 0x82u
#define MSG_STATS_REPLY 0x84u
#define MSG_CALIB_REPLY 0x85u
#define MSG_NACK 0xEEu

/* payload: u32 k, u8 flags, f32 y_theta, f32 y_phi */
#define LEN_STEP 13u
/* payload: f32 x0[5] */
#define LEN_RESET 20u
/* payload: u32 n */
#define LEN_CALIB 4u
/* payload: u32 k, u8 status, f32 u, f32 u_prev, f32 x_hat[5], u32 ticks_ekf, ticks_nn, ticks_frame,
 *          u16 err_crc, err_header, err_seq, err_value */
#define LEN_STEP_REPLY 53u
/* payload: u16 err_crc, err_header, err_seq, err_value, u32 sync_skipped, stack_high_water, stack_reserve,
 *          uart_overruns, u8 nn_fixed */
#define LEN_STATS_REPLY 25u
#define LEN_RESET_ACK LEN_STATS_REPLY /* the same payload */
/* payload: u32 n, u32 ticks */
#define LEN_CALIB_REPLY 8u
/* payload: u8 reason, u8 type, u16 err_crc, err_header, err_seq, err_value */
#define LEN_NACK 10u

#define NACK_BAD_CRC 1u
#define NACK_BAD_HEADER 2u /* unknown type or wrong length for the type */
#define NACK_SEQUENCE 3u   /* step index neither the next one nor a repeat of the last one */
#define NACK_NOT_READY 4u  /* STEP before RESET */
#define NACK_BAD_VALUE 5u  /* non-finite measurement or state */
#define NACK_OUT_OF_RANGE 6u /* a STEP's |y| beyond STEP_Y_ABS_MAX */

/* Largest |y| [rad] of a STEP's measurement (towkite.embedded.protocol.STEP_Y_ABS_MAX_RAD says why 1000 rad).
 * A STEP beyond it, like a non-finite one, is refused before it touches the filter, and counted in err_value. */
#define STEP_Y_ABS_MAX 1000.0f

#define STEP_FLAG_CONTROL 0x01u
#define STEP_STATUS_OK 0u
#define STEP_STATUS_REPEAT 1u /* reply of an already processed step, resent unchanged */

typedef enum {
    PROTO_NONE = 0,   /* byte consumed, no complete frame yet */
    PROTO_FRAME,      /* a frame with a valid CRC is in rx->type / rx->payload */
    PROTO_BAD_CRC,    /* a complete frame failed its CRC: drop it */
    PROTO_BAD_HEADER, /* unknown type or length: drop it */
} proto_event;

typedef struct {
    uint8_t state;
    uint8_t type;
    uint8_t len;
    uint8_t n;
    uint8_t crc_lo;
    uint8_t payload[PROTO_MAX_PAYLOAD];
    uint32_t sync_skipped; /* bytes dropped while hunting for the sync pair */
} proto_rx;

void proto_rx_init(proto_rx *rx);
/* Feeds one received byte; the CRC is checked when the frame's last byte arrives. */
proto_event proto_feed(proto_rx *rx, uint8_t byte);
/* Writes a complete frame into out (at least len + PROTO_OVERHEAD bytes); returns its size. */
size_t proto_encode(uint8_t type, const uint8_t *payload, uint8_t len, uint8_t *out);
/* Expected payload length of a host -> target type, or -1 for an unknown type. */
int proto_request_length(uint8_t type);

/* Little-endian packing helpers. */
void put_u16(uint8_t *p, uint16_t v);
void put_u32(uint8_t *p, uint32_t v);
void put_f32(uint8_t *p, float v);
uint32_t get_u32(const uint8_t *p);
float get_f32(const uint8_t *p);

#endif
