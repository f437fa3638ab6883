/**
 * @file car_e2e.c
 *
 * @brief E2E protection of car.dbc frames (see car_e2e.h). Mirrors firmware_proto/e2e.py.
 */

#include "car_e2e.h"

#define CAR_E2E_CRC8_POLY (0x2Fu)
#define CAR_E2E_CRC8_INIT (0xFFu)
#define CAR_E2E_CRC8_XOR_OUT (0xFFu)

static uint8_t crc8_update(uint8_t crc_in, uint8_t byte)
{
    uint8_t crc = (uint8_t)(crc_in ^ byte);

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

car_e2e_status_t car_e2e_check(const uint8_t *payload, size_t length, size_t expected_length, uint8_t data_id,
                               uint8_t max_delta_counter, uint8_t *reference)
{
    car_e2e_status_t status;
    uint8_t counter;
    uint8_t delta;

    if ((length != expected_length) || !car_e2e_crc_ok(payload, length, data_id)) {
        return CAR_E2E_ERROR;
    }

    counter = (uint8_t)(payload[1] & 0x0Fu);

    if (*reference == CAR_E2E_NO_REFERENCE) {
        status = CAR_E2E_OK;
    } else {
        delta = car_e2e_counter_delta(*reference, counter);

        if (delta == 0u) {
            return CAR_E2E_REPEATED;
        } else if (delta == 1u) {
            status = CAR_E2E_OK;
        } else if (delta <= max_delta_counter) {
            status = CAR_E2E_OKSOMELOST;
        } else {
            status = CAR_E2E_WRONGSEQUENCE;
        }
    }

    *reference = counter;

    return status;
}

void car_e2e_sm_reset(car_e2e_sm_t *sm)
{
    for (size_t i = 0u; i < CAR_E2E_WINDOW_MAX; i++) {
        sm->window[i] = -1;
    }

    sm->top = 0u;
    sm->ok_count = 0u;
    sm->error_count = 0u;
    sm->state = CAR_E2E_NODATA;
}

static bool is_new_data(int status)
{
    return (status == (int)CAR_E2E_OK) || (status == (int)CAR_E2E_OKSOMELOST);
}

static bool is_error(int status)
{
    return (status == (int)CAR_E2E_ERROR) || (status == (int)CAR_E2E_REPEATED)
           || (status == (int)CAR_E2E_WRONGSEQUENCE);
}

car_e2e_sm_state_t car_e2e_sm_add(car_e2e_sm_t *sm, const car_e2e_sm_config_t *config, car_e2e_status_t status)
{
    int old;

    if (sm->state == CAR_E2E_NODATA) {
        if (is_new_data((int)status) || (status == CAR_E2E_WRONGSEQUENCE)) {
            sm->state = CAR_E2E_INIT;
        }

        return sm->state;
    }

    old = sm->window[sm->top];

    if (is_new_data(old)) {
        sm->ok_count--;
    } else if (is_error(old)) {
        sm->error_count--;
    } else {
        /* an empty slot (-1) or NONEWDATA: neither count */
    }

    sm->window[sm->top] = (int8_t)status;
    sm->top = (uint8_t)((sm->top + 1u) % config->window_size);

    if (is_new_data((int)status)) {
        sm->ok_count++;
    } else if (is_error((int)status)) {
        sm->error_count++;
    } else {
        /* NONEWDATA: neither count */
    }

    if (sm->state == CAR_E2E_INIT) {
        if (sm->error_count > config->max_error_init) {
            sm->state = CAR_E2E_INVALID;
        } else if (sm->ok_count >= config->min_ok_init) {
            sm->state = CAR_E2E_VALID;
        } else {
            /* INIT stays INIT */
        }
    } else if (sm->state == CAR_E2E_VALID) {
        if (sm->error_count > config->max_error_valid) {
            sm->state = CAR_E2E_INVALID;
        }
    } else if ((sm->ok_count >= config->min_ok_invalid) && (sm->error_count <= config->max_error_invalid)) {
        sm->state = CAR_E2E_VALID;
    } else {
        /* INVALID stays INVALID */
    }

    return sm->state;
}
