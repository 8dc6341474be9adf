# firmware/: the board's end of the wire in C (docs/firmware.md).
#   make -C firmware host      build/libambcore.so (the core for amb-hil serve --board c)
#   make -C firmware fuzz      build/fuzz_parser (ASan + UBSan)
#   make -C firmware firmware  the STM32G474 .elf/.bin (needs arm-none-eabi-gcc)
#   make -C firmware qemu      the mps2-an386 smoke-test image
CC       ?= cc
BUILD    ?= build
CORE     := core/amb_wire.c core/amb_board.c core/amb_fw.c
CORE_H   := core/amb_wire.h core/amb_board.h core/amb_fw.h core/amb_hal.h
WARN     := -Wall -Wextra -Werror -Wshadow -Wdouble-promotion -Wconversion -Wno-sign-conversion
CSTD     := -std=c11 -ffp-contract=off
HOST_CFLAGS := $(CSTD) $(WARN) -O2 -fPIC -Icore

.PHONY: host fuzz firmware qemu clean

host: $(BUILD)/libambcore.so

$(BUILD)/libambcore.so: $(CORE) $(CORE_H) host/hal_host.c host/host_api.c | $(BUILD)
	$(CC) $(HOST_CFLAGS) -shared -o $@ $(CORE) host/hal_host.c host/host_api.c -lm

fuzz: $(BUILD)/fuzz_parser

$(BUILD)/fuzz_parser: $(CORE) $(CORE_H) host/hal_host.c host/fuzz_parser.c | $(BUILD)
	$(CC) $(CSTD) $(WARN) -O1 -g -fno-omit-frame-pointer -fsanitize=address,undefined \
	  -fno-sanitize-recover=all -Icore -o $@ $(CORE) host/hal_host.c host/fuzz_parser.c -lm

$(BUILD):
	mkdir -p $@

clean:
	rm -rf $(BUILD)
