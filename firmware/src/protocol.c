#include "protocol.h"

#include <string.h>

#include "crc16.h"

enum { S_SYNC0 = 0, S_SYNC1, S_TYPE, S_LEN, S_PAYLOAD, S_CRC_LO, S_CRC_HI };

void proto_rx_init(proto_rx *rx)
{
    memset(rx, 0, sizeof *rx);
    rx->state = S_SYNC0;
}

int proto_request_length(uint8_t type)
{
    switch (type) {
    case MSG_STEP:
        return (int)LEN_STEP;
    case MSG_RESET:
        return (int)LEN_RESET;
    case MSG_SHUTDOWN:
    case MSG_STATS:
        return 0;
    case MSG_CALIB:
        return (int)LEN_CALIB;
    default:
        return -1;
    }
}

proto_event proto_feed(proto_rx *rx, uint8_t byte)
{
    switch (rx->state) {
    case S_SYNC0:
        if (byte == PROTO_SYNC0) {
            rx->state = S_SYNC1;
        } else {
            rx->sync_skipped++;
        }
        return PROTO_NONE;
    case S_SYNC1:
        if (byte == PROTO_SYNC1) {
            rx->state = S_TYPE;
        } else if (byte != PROTO_SYNC0) {
            rx->sync_skipped += 2u;
            rx->state = S_SYNC0;
        } else {
            rx->sync_skipped++;
        }
        return PROTO_NONE;
    case S_TYPE:
        rx->type = byte;
        rx->state = S_LEN;
        return PROTO_NONE;
    case S_LEN: {
        const int expected = proto_request_length(rx->type);
        if (expected < 0 || byte != (uint8_t)expected) {
            rx->state = S_SYNC0;
            return PROTO_BAD_HEADER;
        }
        rx->len = byte;
        rx->n = 0;
        rx->state = (byte == 0u) ? S_CRC_LO : S_PAYLOAD;
        return PROTO_NONE;
    }
    case S_PAYLOAD:
        rx->payload[rx->n++] = byte;
        if (rx->n == rx->len) {
            rx->state = S_CRC_LO;
        }
        return PROTO_NONE;
    case S_CRC_LO:
        rx->crc_lo = byte;
        rx->state = S_CRC_HI;
        return PROTO_NONE;
    case S_CRC_HI: {
        rx->state = S_SYNC0;
        uint8_t head[2] = {rx->type, rx->len};
        uint16_t crc = crc16_update(CRC16_INIT, head, 2u);
        crc = crc16_update(crc, rx->payload, rx->len);
        const uint16_t got = (uint16_t)(rx->crc_lo | ((uint16_t)byte << 8));
        return (crc == got) ? PROTO_FRAME : PROTO_BAD_CRC;
    }
    default:
        rx->state = S_SYNC0;
        return PROTO_NONE;
    }
}

size_t proto_encode(uint8_t type, const uint8_t *payload, uint8_t len, uint8_t *out)
{
    out[0] = PROTO_SYNC0;
    out[1] = PROTO_SYNC1;
    out[2] = type;
    out[3] = len;
    if (len > 0u) {
        memcpy(out + 4, payload, len);
    }
    const uint16_t crc = crc16_update(CRC16_INIT, out + 2, (size_t)len + 2u);
    out[4 + len] = (uint8_t)(crc & 0xFFu);
    out[5 + len] = (uint8_t)(crc >> 8);
    return (size_t)len + PROTO_OVERHEAD;
}

void put_u16(uint8_t *p, uint16_t v)
{
    memcpy(p, &v, 2);
}

void put_u32(uint8_t *p, uint32_t v)
{
    memcpy(p, &v, 4);
}

void put_f32(uint8_t *p, float v)
{
    memcpy(p, &v, 4);
}

uint32_t get_u32(const uint8_t *p)
{
    uint32_t v;
    memcpy(&v, p, 4);
    return v;
}

float get_f32(const uint8_t *p)
{
    float v;
    memcpy(&v, p, 4);
    return v;
}
