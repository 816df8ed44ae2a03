# motorid firmware for an Arduino Uno (ATmega328P, 16 MHz) and its tools.
#
#   make                      build/motorid-uno.elf and .hex
#   make size                 flash and RAM use (fails above 8 KB flash or 1 KB RAM)
#   make flash PORT=/dev/ttyACM0   upload with avrdude through the Uno bootloader
#   make test                 host unit tests of core/ (ASan + UBSan), protocol vectors
#   make test-avr             the speed loop's vectors on a simulated ATmega328P (simavr), as
#                             the Uno runs it (avr/speed_loop.S) and as core/speed_loop.c, and
#                             the framing's assembly (avr/frame_put.S) against core/frame.c
#   make sim                  build/uno-sim, the simavr harness (firmware in the loop)
#
# Hardware settings (reported to the host in INFO):
#   BAUD=1000000|115200  ENCODER_CPR=counts/rev after x4  SUPPLY_MV=bridge supply
#   PWM_PRESCALER=1 (62.5 kHz, TB6612FNG) | 8 (7.8 kHz, L298N)
#   CURRENT_SENSE=0 (no sensor) | 1 (bidirectional) | 2 (magnitude only), on A0, with
#   CURRENT_MV_PER_A (sensitivity), CURRENT_ZERO_MV (output at 0 A), CURRENT_REF_MV (ADC ref)
# A different setting needs its own BUILD folder, e.g. make BAUD=115200 BUILD=build/115200.
# ANNOUNCE_VERSION=N makes INFO announce protocol version N (a test build for the host's
# version check; the firmware still speaks v2).

MCU ?= atmega328p
F_CPU ?= 16000000UL
BAUD ?= 1000000
# keep ENCODER_CPR's and SUPPLY_MV's defaults equal to those of core/device.h
ENCODER_CPR ?= 4000
SUPPLY_MV ?= 12000
PWM_PRESCALER ?= 1
# keep the CURRENT_* defaults equal to those of core/device.h
CURRENT_SENSE ?= 0
CURRENT_MV_PER_A ?= 185
CURRENT_ZERO_MV ?= 2500
CURRENT_REF_MV ?= 5000
ANNOUNCE_VERSION ?=
BUILD ?= build
PORT ?= /dev/ttyACM0
PYTHON ?= python3
AVRDUDE ?= avrdude
AVRDUDE_CONF ?=

FLASH_LIMIT := 8192
RAM_LIMIT := 1024

CC := avr-gcc
OBJCOPY := avr-objcopy
AVRSIZE := avr-size
HOSTCC ?= gcc

# core/hal.h includes the port's hal_port.h from the include path: avr/ here, test/ on the host.
CALIBRATION := -DDEVICE_ENCODER_CPR=$(ENCODER_CPR)u -DDEVICE_SUPPLY_MV=$(SUPPLY_MV)u \
               -DDEVICE_CURRENT_SENSE=$(CURRENT_SENSE)u \
               -DDEVICE_CURRENT_MV_PER_A=$(CURRENT_MV_PER_A)u \
               -DDEVICE_CURRENT_ZERO_MV=$(CURRENT_ZERO_MV) -DDEVICE_CURRENT_REF_MV=$(CURRENT_REF_MV)u \
               $(if $(ANNOUNCE_VERSION),-DANNOUNCE_VERSION=$(ANNOUNCE_VERSION)u)
CONFIG := -DF_CPU=$(F_CPU) -DBAUD=$(BAUD)UL -DPWM_PRESCALER=$(PWM_PRESCALER) $(CALIBRATION)
# the Uno's sample tick is avr/tick.S; PORTABLE_TICK=1 builds core/tick.c's C instead
PORTABLE_TICK ?=
ifneq ($(PORTABLE_TICK),)
CONFIG += -DPORTABLE_TICK
endif
# the link's per-byte paths are avr/frame_put.S; C_FRAMING=1 builds core/frame.c's and
# avr/hal_avr.c's C instead (the firmware benchmark measures both)
C_FRAMING ?=
ifneq ($(C_FRAMING),)
CONFIG += -DPORTABLE_FRAMING
endif
# -Os and three optimisations off that make this code larger on the AVR (about 250 bytes of
# the 8 KB flash budget: `make size`); the timed paths are in assembly (avr/tick.S)
OPT := -Os -fno-gcse -fno-move-loop-invariants -fshort-enums
CFLAGS := -mmcu=$(MCU) $(CONFIG) -Iavr -std=c99 -g $(OPT) -Wall -Wextra -Werror -flto -mrelax $(TUNE) \
          -ffunction-sections -fdata-sections
LDFLAGS := -mmcu=$(MCU) -g $(OPT) -Wall -Wextra -Werror -flto -mrelax $(TUNE) -Wl,--gc-sections

CORE_SRC := core/crc16.c core/frame.c core/excitation.c core/speed_loop.c core/setpoints.c \
            core/tick.c core/device.c
FW_SRC := $(CORE_SRC) avr/hal_avr.c avr/main.c \
          $(if $(PORTABLE_TICK),,avr/tick.S avr/speed_loop.S $(if $(C_FRAMING),,avr/frame_put.S))
FW_OBJ := $(patsubst %.S,$(BUILD)/avr-obj/%.o,$(patsubst %.c,$(BUILD)/avr-obj/%.o,$(FW_SRC)))
HEADERS := $(wildcard core/*.h avr/*.h)
ELF := $(BUILD)/motorid-uno.elf
HEX := $(BUILD)/motorid-uno.hex

HOST_SRC := $(CORE_SRC) test/fake_hal.c test/test_core.c test/test_device.c
HOST_CFLAGS := -std=c99 -g -O1 -Wall -Wextra -Werror -fsanitize=address,undefined \
               -fno-sanitize-recover=all -fno-omit-frame-pointer
# the host tests run a device with a current sensor (the fake's), whatever the board has
HOST_CALIBRATION := -DDEVICE_ENCODER_CPR=$(ENCODER_CPR)u -DDEVICE_SUPPLY_MV=$(SUPPLY_MV)u \
                    -DDEVICE_CURRENT_SENSE=1u -DDEVICE_CURRENT_MV_PER_A=$(CURRENT_MV_PER_A)u \
                    -DDEVICE_CURRENT_ZERO_MV=$(CURRENT_ZERO_MV) \
                    -DDEVICE_CURRENT_REF_MV=$(CURRENT_REF_MV)u
TEST_BIN := $(BUILD)/host/test_core
PRBS_VECTORS := $(BUILD)/host/prbs.txt

SIM_BIN := $(BUILD)/uno-sim
SIM_CFLAGS := -std=gnu99 -O2 -Wall -Wextra -Werror -I/usr/include/simavr
SIM_LIBS := -lsimavrparts -lsimavr -lpthread -lutil -lm

.PHONY: all size flash test test-avr sim clean FORCE

all: $(ELF) $(HEX)

# rebuild when a hardware setting changes
$(BUILD)/config.txt: FORCE
	@mkdir -p $(BUILD)
	@echo '$(CFLAGS)' | cmp -s - $@ || echo '$(CFLAGS)' > $@

$(BUILD)/avr-obj/%.o: %.c $(HEADERS) $(BUILD)/config.txt
	@mkdir -p $(dir $@)
	$(CC) $(CFLAGS) -c $< -o $@

$(BUILD)/avr-obj/%.o: %.S $(BUILD)/config.txt
	@mkdir -p $(dir $@)
	$(CC) -mmcu=$(MCU) -c $< -o $@

$(ELF): $(FW_OBJ)
	$(CC) $(LDFLAGS) $^ -o $@

$(HEX): $(ELF)
	$(OBJCOPY) -O ihex -R .eeprom $< $@

size: $(ELF)
	@$(AVRSIZE) -A $(ELF) | awk -v fl=$(FLASH_LIMIT) -v rl=$(RAM_LIMIT) ' \
	  $$1 == ".text" || $$1 == ".data" { flash += $$2 } \
	  $$1 == ".data" || $$1 == ".bss" || $$1 == ".noinit" { ram += $$2 } \
	  END { printf "flash: %d bytes (limit %d)\nram: %d bytes (limit %d)\n", flash, fl, ram, rl; \
	        if (flash > fl || ram > rl) { print "over the size limit"; exit 1 } }'

# avrdude is checked before anything is built, so that its absence is one line
ifneq ($(filter flash,$(MAKECMDGOALS)),)
ifeq ($(shell command -v $(AVRDUDE) 2>/dev/null),)
$(error $(AVRDUDE) not found: install avrdude (Debian/Ubuntu: sudo apt-get install avrdude), or use the Arduino IDE's: make flash AVRDUDE=<its avrdude> AVRDUDE_CONF=<its avrdude.conf>)
endif
endif

flash: $(HEX)
	$(AVRDUDE) $(if $(AVRDUDE_CONF),-C $(AVRDUDE_CONF)) -p m328p -c arduino -P $(PORT) -b 115200 \
	  -D -U flash:w:$(HEX):i

$(TEST_BIN): $(HOST_SRC) $(HEADERS) test/fake_hal.h test/hal_port.h test/check.h
	@mkdir -p $(dir $@)
	$(HOSTCC) $(HOST_CFLAGS) -Itest $(HOST_CALIBRATION) $(HOST_SRC) -o $@

$(PRBS_VECTORS): test/prbs_vectors.py
	@mkdir -p $(dir $@)
	$(PYTHON) test/prbs_vectors.py $@

test: $(TEST_BIN) $(PRBS_VECTORS)
	$(TEST_BIN) ../tests/vectors $(PRBS_VECTORS)

AVR_TEST := $(BUILD)/avr-test
SPEED_LOOP_VECTORS := ../tests/vectors/speed-loop-v2.txt

$(AVR_TEST)/speed_loop_vectors.h: $(SPEED_LOOP_VECTORS) test/speed_loop_vectors.py
	@mkdir -p $(dir $@)
	$(PYTHON) test/speed_loop_vectors.py $< $@

# the same vectors through the assembly (the Uno's) and through the C, both on the AVR
$(AVR_TEST)/speed_loop_c.o: core/speed_loop.c $(HEADERS)
	@mkdir -p $(dir $@)
	$(CC) -mmcu=$(MCU) -DF_CPU=$(F_CPU) -DPORTABLE_TICK -Dspeed_loop_step=speed_loop_step_c \
	  -Dspeed_loop_start=speed_loop_start_c -Iavr -std=gnu99 -Os -Wall -Wextra -Werror -c $< -o $@

$(AVR_TEST)/speed-loop-asm.elf: test/avr_speed_loop.c core/speed_loop.c avr/speed_loop.S $(HEADERS) $(AVR_TEST)/speed_loop_vectors.h $(AVR_TEST)/speed_loop_c.o
	$(CC) -mmcu=$(MCU) -DF_CPU=$(F_CPU) -DDIFFERENTIAL -Iavr -I$(AVR_TEST) -std=gnu99 -Os -Wall \
	  -Wextra -Werror test/avr_speed_loop.c core/speed_loop.c avr/speed_loop.S \
	  $(AVR_TEST)/speed_loop_c.o -o $@

$(AVR_TEST)/speed-loop-c.elf: test/avr_speed_loop.c core/speed_loop.c $(HEADERS) $(AVR_TEST)/speed_loop_vectors.h
	$(CC) -mmcu=$(MCU) -DF_CPU=$(F_CPU) -DPORTABLE_TICK -Iavr -I$(AVR_TEST) -std=gnu99 -Os -Wall \
	  -Wextra -Werror test/avr_speed_loop.c core/speed_loop.c -o $@

# the framing's assembly (avr/frame_put.S) against core/frame.c's C, renamed frame_*_c (its
# other symbols weak: the assembly build's own core/frame.c provides them)
FRAME_C_SYMS := frame_begin frame_put frame_put_bytes frame_end
$(AVR_TEST)/frame_c.o: core/frame.c $(HEADERS)
	@mkdir -p $(dir $@)
	$(CC) -mmcu=$(MCU) -DF_CPU=$(F_CPU) -DPORTABLE_TICK -Iavr -std=gnu99 -Os -Wall -Wextra -Werror \
	  -c $< -o $@.tmp
	$(OBJCOPY) $(foreach s,$(FRAME_C_SYMS),--redefine-sym $(s)=$(s)_c) --weaken $@.tmp $@
	rm -f $@.tmp

$(AVR_TEST)/frame-put.elf: test/avr_frame_put.c core/frame.c avr/frame_put.S $(HEADERS) $(AVR_TEST)/frame_c.o
	$(CC) -mmcu=$(MCU) -DF_CPU=$(F_CPU) -Iavr -std=gnu99 -Os -Wall -Wextra -Werror \
	  test/avr_frame_put.c core/frame.c avr/frame_put.S $(AVR_TEST)/frame_c.o -o $@

test-avr: $(AVR_TEST)/speed-loop-asm.elf $(AVR_TEST)/speed-loop-c.elf $(AVR_TEST)/frame-put.elf
	@out=$$(timeout 120 simavr -m $(MCU) -f 16000000 $(AVR_TEST)/frame-put.elf 2>&1 \
	       | sed 's/\x1b\[[0-9;]*m//g' | tr '.' '\n'); \
	  echo "$$out" | grep -a "on the AVR"; \
	  echo "$$out" | grep -aq "frame_put assembly against C on the AVR: .* 0 failed" \
	    || { echo "$$out" | grep -a "trial "; exit 1; }
	@for v in asm c; do \
	  out=$$(timeout 120 simavr -m $(MCU) -f 16000000 $(AVR_TEST)/speed-loop-$$v.elf 2>&1 \
	         | sed 's/\x1b\[[0-9;]*m//g' | tr '.' '\n'); \
	  echo "$$out" | grep -a "on the AVR" | sed "s/^/$$v: /"; \
	  echo "$$out" | grep -a "on the AVR" | grep -vq " 0 failed" && { echo "$$out" | grep -a "case \|trial "; exit 1; }; \
	  echo "$$out" | grep -aq "vectors on the AVR: .* 0 failed" || exit 1; \
	  [ $$v = c ] || echo "$$out" | grep -aq "assembly against C on the AVR: .* 0 failed" || exit 1; \
	done

$(SIM_BIN): sim/uno_sim.c sim/motor_plant.c sim/motor_plant.h sim/link.c sim/link.h
	@mkdir -p $(dir $@)
	$(HOSTCC) $(SIM_CFLAGS) sim/uno_sim.c sim/motor_plant.c sim/link.c -o $@ $(SIM_LIBS)

sim: $(SIM_BIN) $(ELF)

clean:
	rm -rf $(BUILD)
