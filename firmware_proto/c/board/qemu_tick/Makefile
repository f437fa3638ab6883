# Instructions per firmware tick on an emulated Cortex-M4: make -C firmware_proto/c/board/qemu_tick run
# Needs gcc-arm-none-eabi, libnewlib-arm-none-eabi and qemu-system-arm (../install-deps).
CC := arm-none-eabi-gcc
OUT ?= build
CORE := ../..
# the version from firmware_proto/c/VERSION, the one place it is set
V_PARTS := $(subst ., ,$(shell cat $(CORE)/VERSION))
CFLAGS := -std=c99 -mcpu=cortex-m4 -mthumb -mfloat-abi=soft -Os -Wall -Wextra -Werror \
          -ffunction-sections -fdata-sections -I$(CORE) \
          -DFW_VERSION_MAJOR=$(word 1,$(V_PARTS))u -DFW_VERSION_MINOR=$(word 2,$(V_PARTS))u \
          -DFW_VERSION_PATCH=$(word 3,$(V_PARTS))u
LDFLAGS := -T mps2.ld -nostartfiles --specs=nano.specs --specs=nosys.specs -Wl,--gc-sections
SRC := $(CORE)/car.c $(CORE)/car_e2e.c $(CORE)/car_fw.c tick_count.c

.PHONY: all run
all: $(OUT)/tick_count.elf

$(OUT)/tick_count.elf: $(SRC) $(wildcard $(CORE)/*.h) $(CORE)/VERSION mps2.ld Makefile
	@mkdir -p $(OUT)
	$(CC) $(CFLAGS) $(SRC) $(LDFLAGS) -o $@

run: $(OUT)/tick_count.elf
	timeout 120 qemu-system-arm -M mps2-an386 -nographic -monitor none -serial stdio -icount shift=10 \
		-semihosting-config enable=on,target=native -kernel $<
