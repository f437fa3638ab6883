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

/*
 * The receive machine of firmware_proto/e2e.py (same codes): a check status per frame, in the manner
 * of AUTOSAR E2E profile 2/22, feeding the E2E supervision state machine. Tied to the Python by a gcc
 * differential test (tests/test_codegen_c.py).
 */

typedef enum {
    CAR_E2E_OK = 0,            /* intact, counter in sequence (or the first frame ever) */
    CAR_E2E_OKSOMELOST = 1,    /* intact, 1 < delta <= max_delta_counter */
    CAR_E2E_REPEATED = 2,      /* intact, delta 0: never new data */
    CAR_E2E_WRONGSEQUENCE = 3, /* intact, delta > max_delta_counter */
    CAR_E2E_NONEWDATA = 4,     /* no frame within the timeout */
    CAR_E2E_ERROR = 5          /* wrong length or CRC (the caller adds the DBC range check) */
} car_e2e_status_t;

typedef enum {
    CAR_E2E_NODATA = 0,
    CAR_E2E_INIT = 1,
    CAR_E2E_VALID = 2,
    CAR_E2E_INVALID = 3
} car_e2e_sm_state_t;

#define CAR_E2E_NO_REFERENCE (0xFFu)
#define CAR_E2E_WINDOW_MAX (100u)

/** Status of a frame (length, CRC, counter); moves *reference to its counter unless ERROR or REPEATED. */
car_e2e_status_t car_e2e_check(const uint8_t *payload, size_t length, size_t expected_length, uint8_t data_id,
                               uint8_t max_delta_counter, uint8_t *reference);

typedef struct {
    uint8_t window_size;       /* 2..CAR_E2E_WINDOW_MAX */
    uint8_t min_ok_init;
    uint8_t max_error_init;
    uint8_t max_error_valid;   /* the error budget */
    uint8_t min_ok_invalid;
    uint8_t max_error_invalid;
} car_e2e_sm_config_t;

typedef struct {
    int8_t window[CAR_E2E_WINDOW_MAX];
    uint8_t top;
    uint8_t ok_count;
    uint8_t error_count;
    car_e2e_sm_state_t state;
} car_e2e_sm_t;

/** Back to NODATA with an empty window (at start and after a silence longer than the timeout). */
void car_e2e_sm_reset(car_e2e_sm_t *sm);

/** Feed one frame's status; returns the new state (data may be used only when it is VALID). */
car_e2e_sm_state_t car_e2e_sm_add(car_e2e_sm_t *sm, const car_e2e_sm_config_t *config, car_e2e_status_t status);

#ifdef __cplusplus
}
#endif

#endif
