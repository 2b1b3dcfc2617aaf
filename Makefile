# Quick start: `make demo` and `make test` on a fresh machine (Python 3.11, pip, apt).
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
RIG    := $(VENV)/bin/rig
STAMP  := $(VENV)/.installed

.PHONY: setup model demo test test-slow test-hardware bench clean proto

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip

# pyrealsense2 and open3d link against libusb-1.0 from the system.
$(STAMP): pyproject.toml | $(PY)
	@ldconfig -p | grep -q 'libusb-1.0.so.0' || { \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get install -y -q libusb-1.0-0 || { $$SUDO apt-get update -q && $$SUDO apt-get install -y -q libusb-1.0-0; }; }
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

# The default person-segmentation model (MediaPipe Selfie Segmentation, converted to ONNX once).
model: $(STAMP)
	$(RIG) models build

demo: model
	$(RIG) demo

# The rig's own protobuf messages: regenerate the committed _pb2 modules after editing a .proto
# (grpcio-tools' bundled protoc; the rig machines have no protoc, so the output is committed).
PROTO_DIR := rig/format/proto
proto: $(STAMP)
	cd $(PROTO_DIR) && $(abspath $(PY)) -m grpc_tools.protoc -I. --python_out=. lidar_rig/*.proto

test: model
	$(PY) -m pytest -m "not slow and not hardware" -q

test-slow: model
	$(PY) -m pytest -m "slow" -q

# On the lab laptop with the devices attached (docs/lab-setup.md).
test-hardware: model
	RIG_HARDWARE=1 $(PY) -m pytest -m hardware -v

bench: model
	$(RIG) bench accuracy --quick
	$(RIG) bench speed --people 1 3

clean:
	rm -rf $(VENV) build *.egg-info
