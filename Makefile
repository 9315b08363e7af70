# Two commands do everything on a fresh machine:
#   make demo   set up, then run the main job on the embedded simulation
#   make test   set up, then run the whole test suite
# `make setup` is idempotent and returns at once when nothing changed.

PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.cortex-setup
PLUGINS := $(sort $(dir $(wildcard plugins/embodiments/*/pyproject.toml plugins/tasks/*/pyproject.toml)))
export MUJOCO_GL ?= egl

.PHONY: setup test demo bench clean peers

setup: $(STAMP)

$(STAMP): pyproject.toml $(addsuffix pyproject.toml,$(PLUGINS))
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip setuptools wheel
	# torch first: the CPU wheel on disk. A loose torch requirement would pull a CUDA build.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q --no-build-isolation -e '.[test,serve,ur]' $(addprefix -e ,$(PLUGINS))
	touch $(STAMP)

test: setup
	$(PY) -m pytest

demo: setup
	$(PY) scripts/demo.py

bench: setup
	for b in benchmarks/*.py; do $(PY) $$b || exit 1; done

# ---------------------------------------------------------------- peer baselines (issue 20; not part of `make test`)
# `make peers` builds .venv-peers: LeRobot 0.4.4 beside this SDK, for peers/serve_lerobot.py and `lerobot-train`.
# LeRobot pins torch < 2.11 and torchvision < 0.26; it is installed with --no-deps on the CPU torch this SDK uses
# (the wheel on disk; a loose torch requirement would pull a CUDA build), with the dependencies it imports.
# PyPI's torchvision is a CUDA build whose compiled ops cannot load on CPU torch: peers/cortex_torchvision_ops.py
# (loaded by a .pth file) lets its Python side import. torchcodec decodes the dataset's videos with FFmpeg's
# libraries (Debian's ffmpeg; torchvision >= 0.26 has no VideoReader); 0.13.0 is the torchcodec built for torch 2.13
# (0.10, within LeRobot's pin, and 0.14 fail to load on it: undefined c10 symbols).
PEERS_VENV := .venv-peers
PEERS_PY := $(PEERS_VENV)/bin/python
PEERS_STAMP := $(PEERS_VENV)/.cortex-peers
LEROBOT_PINS := lerobot==0.4.4 torchvision==0.28.0 torchcodec==0.13.0
LEROBOT_DEPS := "datasets>=4,<5" "diffusers>=0.27.2,<0.36" "huggingface-hub>=0.34.2,<0.36" "accelerate>=1.10,<2" \
	"einops>=0.8,<0.9" "opencv-python-headless>=4.9,<4.13" "av>=15,<16" "jsonlines>=4,<5" "packaging>=24.2,<26" \
	draccus==0.10.0 "gymnasium>=1.1.1,<2" "deepdiff>=7.0.1,<9" "imageio[ffmpeg]>=2.34,<3" "termcolor>=2.4,<4" \
	"setuptools>=71,<81" "pyserial>=3.5,<4"
# What `import cortex_sdk.runtime` needs besides torch (the SDK itself goes in with --no-deps).
PEERS_SDK_DEPS := "mujoco>=3.2" "mink>=1.0" "ruckig>=0.12" "qpsolvers>=4.0" "osqp>=0.6" "daqp>=0.5" "pyarrow>=14" \
	"safetensors>=0.4" "scipy>=1.10" "tqdm>=4.60" "pillow>=9" "websockets>=12"

peers: $(PEERS_STAMP)

$(PEERS_STAMP): Makefile peers/cortex_torchvision_ops.py
	ldconfig -p | grep -q 'libavcodec\.so' || { test "$$(id -u)" = 0 && apt-get update -qq && \
		DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends ffmpeg; } || \
		{ echo "torchcodec needs FFmpeg's libraries: run 'sudo apt-get install ffmpeg', then make peers"; exit 1; }
	test -x $(PEERS_PY) || $(PYTHON) -m venv $(PEERS_VENV)
	$(PEERS_PY) -m pip install -q --upgrade pip
	$(PEERS_PY) -m pip install -q torch==2.13.0
	$(PEERS_PY) -m pip install -q --no-deps $(LEROBOT_PINS)
	$(PEERS_PY) -m pip install -q $(LEROBOT_DEPS) $(PEERS_SDK_DEPS)
	$(PEERS_PY) -m pip install -q --no-deps --no-build-isolation -e .
	printf '%s\nimport cortex_torchvision_ops; cortex_torchvision_ops.install()\n' "$(CURDIR)/peers" \
		> "$$($(PEERS_PY) -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')/cortex_peers.pth"
	# CPU torch only, and every part imports: LeRobot's policies and trainer, video decoding, this SDK's server.
	$(PEERS_PY) -c "import torch; assert torch.version.cuda is None, torch.__version__; \
		import torchvision, torchcodec.decoders, lerobot.policies.act.modeling_act, \
		lerobot.policies.diffusion.modeling_diffusion, lerobot.scripts.lerobot_train, cortex_sdk.runtime.serve"
	touch $(PEERS_STAMP)

clean:
	rm -rf $(VENV) $(PEERS_VENV) build *.egg-info
