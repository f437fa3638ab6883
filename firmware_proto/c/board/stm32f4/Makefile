# The firmware core and the STM32F405 example port for Cortex-M4: make -C firmware_proto/c/board/stm32f4
# Needs Debian's gcc-arm-none-eabi and libnewlib-arm-none-eabi (../install-deps). Output in $(OUT).
CC := arm-none-eabi-gcc
SIZE := arm-none-eabi-size
OUT ?= build
CORE := ../..
CFLAGS := -std=c99 -mcpu=cortex-m4 -mthumb -mfloat-abi=soft -Os -g -Wall -Wextra -Werror \
          -ffunction-sections -fdata-sections -fno-common -I$(CORE) -I.
LDFLAGS := -T stm32f405.ld -nostartfiles --specs=nano.specs --specs=nosys.specs -Wl,--gc-sections \
           -Wl,-Map=$(OUT)/car_fw_stm32f4.map
SRC := $(CORE)/car.c $(CORE)/car_e2e.c $(CORE)/car_fw.c port.c startup.c

.PHONY: all size clean
all: $(OUT)/car_fw_stm32f4.elf

$(OUT)/car_fw_stm32f4.elf: $(SRC) $(wildcard $(CORE)/*.h) stm32f405.ld Makefile
	@mkdir -p $(OUT)
	$(CC) $(CFLAGS) $(SRC) $(LDFLAGS) -o $@

size: $(OUT)/car_fw_stm32f4.elf
	$(SIZE) $<

clean:
	rm -rf $(OUT)
