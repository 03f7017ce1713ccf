# The certified controller: EKF, network and step logic, and an example that feeds it measurements.
#
#   make host [NN=float|q15]   build/host-$(NN)/example with the host's gcc; run: build/host-float/example < steps.txt
#   make arm [NN=float|q15]    build/arm-$(NN)/libtowkite_controller.a and example.elf for the Cortex-M3
#                              (arm-none-eabi-gcc, newlib; the example links against newlib's stubs only)
#
# NN=float is the network the certificate holds for (README.md); q15 is the fixed-point build, not certified.
# Everything needed is in this directory: src/ (hand-written), gen/ (generated from weights.json), example/.

NN ?= float
ifeq ($(NN),float)
  NN_FIXED := 0
else ifeq ($(NN),q15)
  NN_FIXED := 1
else
  $(error NN must be float or q15, got '$(NN)')
endif

HOST_CC ?= gcc
CROSS ?= arm-none-eabi-
BUILD := build
SRCS := src/ekf.c src/controller.c src/node.c src/fastmath.c src/protocol.c src/crc16.c src/nn_$(if $(filter 1,$(NN_FIXED)),q15,f32).c
GEN_SRCS := gen/ekf_model.c
HDRS := $(wildcard src/*.h gen/*.h)

# The host build: IEEE single precision without contraction, so + - * / round as libgcc's soft float does on the
# chip, and the firmware's own sin/cos/tan (fastmath.h) instead of the host's libm.
HOST_CFLAGS := -O2 -std=c11 -ffp-contract=off -fno-fast-math -fsingle-precision-constant -Wdouble-promotion \
               -Werror=double-promotion -DHOST_BUILD -DNN_FIXED=$(NN_FIXED) -include src/fastmath.h -Isrc -Igen

# The Cortex-M3 build: the certified firmware's flags (its Makefile): -Os, the networks at -O2, the generated EKF
# with fastmath.h.
ARCH := -mcpu=cortex-m3 -mthumb -mfloat-abi=soft
ARM_CFLAGS := $(ARCH) -std=c11 -Os -g -fsingle-precision-constant -Wdouble-promotion -Werror=double-promotion \
              -Wall -Wextra -ffunction-sections -fdata-sections -fno-common -DNN_FIXED=$(NN_FIXED) -Isrc -Igen
ARM_GEN_CFLAGS := $(filter-out -Wall -Wextra,$(ARM_CFLAGS)) -Wno-unused-parameter -include src/fastmath.h
ARM_NN_CFLAGS := -O2
ARM_LDFLAGS := $(ARCH) -specs=nosys.specs -Wl,--gc-sections

HOST_DIR := $(BUILD)/host-$(NN)
ARM_DIR := $(BUILD)/arm-$(NN)
ARM_OBJS := $(patsubst %.c,$(ARM_DIR)/%.o,$(SRCS) $(GEN_SRCS))

.PHONY: all host arm clean
all: host arm
host: $(HOST_DIR)/example
arm: $(ARM_DIR)/libtowkite_controller.a $(ARM_DIR)/example.elf

$(HOST_DIR)/example: example/main.c $(SRCS) $(GEN_SRCS) $(HDRS) Makefile
	mkdir -p $(HOST_DIR)
	$(HOST_CC) $(HOST_CFLAGS) -o $@ example/main.c $(SRCS) $(GEN_SRCS) -lm

$(ARM_DIR)/gen/%.o: gen/%.c $(HDRS) Makefile
	mkdir -p $(dir $@)
	$(CROSS)gcc $(ARM_GEN_CFLAGS) -c -o $@ $<

$(ARM_DIR)/src/nn_%.o: src/nn_%.c $(HDRS) Makefile
	mkdir -p $(dir $@)
	$(CROSS)gcc $(ARM_CFLAGS) $(ARM_NN_CFLAGS) -c -o $@ $<

$(ARM_DIR)/src/%.o: src/%.c $(HDRS) Makefile
	mkdir -p $(dir $@)
	$(CROSS)gcc $(ARM_CFLAGS) -c -o $@ $<

$(ARM_DIR)/libtowkite_controller.a: $(ARM_OBJS)
	rm -f $@
	$(CROSS)ar rcs $@ $^

$(ARM_DIR)/example.elf: example/main.c $(ARM_DIR)/libtowkite_controller.a
	$(CROSS)gcc $(ARM_CFLAGS) $(ARM_LDFLAGS) -o $@ example/main.c $(ARM_DIR)/libtowkite_controller.a -lm

clean:
	rm -rf $(BUILD)
