# Builds the C example against the static library of engine-capi.
#   cargo build --release -p engine-capi && make -C examples/c
# Run: examples/c/detect engine-std/assets/demo/gaze-detr-demo-m4.safetensors FRAME.pgm
ROOT   ?= ../..
CC     ?= cc
CFLAGS ?= -std=c99 -O2 -Wall -Wextra -Werror
LIB    ?= $(ROOT)/target/release/libgaze_detr.a

detect: detect.c $(ROOT)/engine-capi/include/gaze_detr.h $(LIB)
	$(CC) $(CFLAGS) -I $(ROOT)/engine-capi/include detect.c $(LIB) -lpthread -ldl -lm -o $@

clean:
	rm -f detect

.PHONY: clean
