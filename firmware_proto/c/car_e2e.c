/**
 * @file car_e2e.c
 *
 * @brief E2E protection of car.dbc frames (see car_e2e.h). Mirrors firmware_proto/e2e.py.
 */

#include "car_e2e.h"

#define CAR_E2E_CRC8_POLY (0x2Fu)
#define CAR_E2E_CRC8_INIT (0xFFu)
#define CAR_E2E_CRC8_XOR_OUT (0xFFu)

static uint8_t crc8_update(uint8_t crc, uint8_t byte)
{
    crc ^= byte;

    for (int bit = 0; bit < 8; bit++) {
        if ((crc & 0x80u) != 0u) {
            crc = (uint8_t)(((unsigned int)crc << 1) ^ CAR_E2E_CRC8_POLY);
        } else {
            crc = (uint8_t)((unsigned int)crc << 1);
        }
    }

    return crc;
}

uint8_t car_e2e_crc(const uint8_t *payload, size_t length, uint8_t data_id)
{
    uint8_t crc = CAR_E2E_CRC8_INIT;

    for (size_t i = 1u; i < length; i++) {
        crc = crc8_update(crc, payload[i]);
    }

    crc = crc8_update(crc, data_id);

    return (uint8_t)(crc ^ CAR_E2E_CRC8_XOR_OUT);
}

int car_e2e_protect(uint8_t *payload, size_t length, uint8_t data_id)
{
    if (length < 2u) {
        return -1;
    }

    payload[0] = car_e2e_crc(payload, length, data_id);

    return 0;
}

bool car_e2e_crc_ok(const uint8_t *payload, size_t length, uint8_t data_id)
{
    return (length >= 2u) && (payload[0] == car_e2e_crc(payload, length, data_id));
}

uint8_t car_e2e_counter_delta(uint8_t previous, uint8_t current)
{
    return (uint8_t)((current - previous) & 0x0Fu);
}
