/**
 * @file startup.c
 *
 * @brief Reset handler and vector table of the STM32F405/407 example port (no vendor files).
 */

#include <stdint.h>
#include <string.h>

extern uint32_t _sidata, _sdata, _edata, _sbss, _ebss, _estack;
int main(void);
void CAN1_RX0_IRQHandler(void);
void SysTick_Handler(void);

void Reset_Handler(void)
{
    memcpy(&_sdata, &_sidata, (size_t)((char *)&_edata - (char *)&_sdata));
    memset(&_sbss, 0, (size_t)((char *)&_ebss - (char *)&_sbss));
    (void)main();
    for (;;) {
    }
}

static void Default_Handler(void)
{
    for (;;) { /* a fault stops the core; the brake PWMs keep their last compare, the car's watchdog is the
                * rig's CAR_STATUS timeout: a board should also arm the IWDG (independent watchdog) */
    }
}

typedef void (*vector_t)(void);

__attribute__((section(".isr_vector"), used)) static const vector_t vectors[16 + 21] = {
    (vector_t)(uintptr_t)&_estack, Reset_Handler,
    Default_Handler, Default_Handler, Default_Handler, Default_Handler, Default_Handler, /* NMI .. UsageFault */
    0, 0, 0, 0, Default_Handler, Default_Handler, 0, Default_Handler, SysTick_Handler,
    [16 + 20] = CAN1_RX0_IRQHandler,
};
