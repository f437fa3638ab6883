/**
 * @file car_e2e.h
 *
 * @brief E2E protection of car.dbc frames, in the manner of AUTOSAR E2E profile 2.
 *
 * Byte 0 of every frame is CRC-8/AUTOSAR (polynomial 0x2F, init 0xFF, final XOR 0xFF) over
 * bytes 1..length-1 followed by the frame's 8-bit data ID (car_e2e_ids.h). The low nibble of
 * byte 1 is a 4-bit rolling counter, packed by the generated car.c like any other signal.
 * Mirrors firmware_proto/e2e.py.
 */

#ifndef CAR_E2E_H
#define CAR_E2E_H

#ifdef __cplusplus
extern "C" {
#endif

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "car_e2e_ids.h"

/** CRC-8/AUTOSAR of payload[1..length-1] and data_id (length >= 2). */
uint8_t car_e2e_crc(const uint8_t *payload, size_t length, uint8_t data_id);

/** Write the CRC into payload[0]; returns -1 if length < 2, else 0. */
int car_e2e_protect(uint8_t *payload, size_t length, uint8_t data_id);

/** True if payload[0] holds the CRC of the rest of the payload and data_id. */
bool car_e2e_crc_ok(const uint8_t *payload, size_t length, uint8_t data_id);

/** Frames advanced from previous to current counter, modulo 16 (0 = repeated). */
uint8_t car_e2e_counter_delta(uint8_t previous, uint8_t current);

#ifdef __cplusplus
}
#endif

#endif
