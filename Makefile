# mmstn: `make model` builds build/model.h5; `make test` runs the suite. Both create .venv first
# (with the extras test, detect and onnx).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

SOURCE ?= sfm
SIZE   ?= 224
N_ID   ?= 5
N_EXP  ?= 5
MESH   ?=
BASIS  ?=
# Basel Face Model sources: BFM=01_MorphableModel.mat (bfm2009) or model2017-1_*.h5 (bfm2017),
# EXP=Model_Expression.mat or Exp_Pca.bin (bfm2009 only), UV=paper (the paper's BFM_UV.mat) or a file
BFM    ?=
EXP    ?=
EXP_SCALE ?=
UV     ?=
BUILD  := build
EMBEDDING := $(BUILD)/embedding-$(SOURCE).h5
MODEL  := $(BUILD)/model.h5
# The model of the shipped localiser (weights/mmstn-300w-sfm.pt): SFM, 10 identity + 6 expression.
MODEL_300W := $(BUILD)/model-10-6.h5

ASSET_CODE := $(wildcard mmstn_assets/*.py mmstn_assets/sources/*.py data_recipes/*.py data_recipes/*.toml)
SOURCE_ARGS := --source $(SOURCE) $(if $(MESH),--mesh $(MESH)) $(if $(BASIS),--basis $(BASIS)) \
	$(if $(BFM),--bfm $(BFM)) $(if $(EXP),--expressions $(EXP)) $(if $(EXP_SCALE),--expression-scale $(EXP_SCALE)) $(if $(UV),--uv $(UV))
SOURCE_FILES := $(MESH) $(BASIS) $(BFM) $(EXP) $(filter-out paper,$(UV))
# parameter stamps: changing a variable rebuilds exactly the stages it affects
FLATTEN_PARAMS := $(BUILD)/.flatten-$(SOURCE)-$(N_ID)-$(N_EXP)-$(notdir $(MESH))-$(notdir $(BASIS))-$(notdir $(BFM))-$(notdir $(EXP))-$(EXP_SCALE)-$(notdir $(UV))
REMESH_PARAMS  := $(BUILD)/.remesh-$(SIZE)

.PHONY: venv model model-300w model-aflw weights wheel test demo bench lint clean

venv: $(STAMP)

# CPU torch 2.13.0 first where the venv has no torch: a plain `torch` requirement would pull a CUDA build.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[test,detect,onnx]'
	$(PY) -c "from mmstn_runtime import _jit; _jit.warm_up()"  # numba compiles the kernels once (cached)
	touch $@

# Stage 1: source -> merged, hole-closed, centred model with its symmetric embedding.
$(BUILD)/.flatten-% $(BUILD)/.remesh-%:
	@mkdir -p $(BUILD)
	@rm -f $(BUILD)/$(firstword $(subst -, ,$(notdir $@)))-*
	@touch $@

$(EMBEDDING): $(STAMP) $(ASSET_CODE) $(FLATTEN_PARAMS) $(SOURCE_FILES)
	@mkdir -p $(BUILD)
	$(VENV)/bin/mmstn-assets flatten $(SOURCE_ARGS) --n-identity $(N_ID) --n-expression $(N_EXP) -o $@

# Stage 2: embedding -> geometry-image model (schema v1).
$(MODEL): $(EMBEDDING) $(REMESH_PARAMS)
	$(VENV)/bin/mmstn-assets remesh $(EMBEDDING) --size $(SIZE) -o $@

# also the model of the shipped localiser (below), so that `mmstn normalize` works right after
model: $(MODEL) $(MODEL_300W)
	$(VENV)/bin/mmstn-assets inspect $(MODEL)

MIRROR ?= $(or $(MMSTN_DATA_MIRROR),../shared/data)
model-300w: $(MODEL_300W)
$(MODEL_300W): $(STAMP) $(ASSET_CODE)
	$(VENV)/bin/mmstn-assets build --source sfm --size 224 --n-identity 10 --n-expression 6 -o $@

# The paper's model (configs/paper-aflw.toml): BFM 2009 + 3DDFA expressions over the paper's
# BFM_UV.mat embedding, 5 + 5 components, 112 x 112. Needs the licensed files: BFM=... EXP=...
MODEL_AFLW := $(BUILD)/model-bfm2009-3ddfa-112.h5
model-aflw: $(MODEL_AFLW)
$(MODEL_AFLW): $(STAMP) $(ASSET_CODE) $(BFM) $(EXP)
	@test -n "$(BFM)" -a -n "$(EXP)" || { echo "make model-aflw needs BFM=path/01_MorphableModel.mat EXP=path/Model_Expression.mat (docs/bfm.md)" >&2; exit 2; }
	$(VENV)/bin/mmstn-assets build --source bfm2009 --bfm $(BFM) --expressions $(EXP) --uv paper --size 112 --n-identity 5 --n-expression 5 -o $@

# Retrain the shipped localiser and export it to weights/ (about 10.4 h on 2 CPU cores, the sum of its runs here: weights/README.md): the real
# 300-W faces (configs/300w.toml), their profiled views (mmstn profile), then the fine-tuning on
# both (configs/300w-lp-finetune.toml), its second cycle (configs/300w-lp-refine.toml), a third
# with the wing loss (configs/300w-lp-wing.toml, from the second's best.pt), a fourth with a
# residual block per stage (configs/300w-lp-wing-deep.toml), three more of that recipe
# (configs/300w-lp-wing-deep2.toml to -deep4.toml), an eighth on a second profiling too
# (configs/300w-lp-wing-deep5.toml) and a ninth, shorter (-deep6.toml; docs/training.md, "Large poses").
weights: $(MODEL_300W)
	$(VENV)/bin/mmstn train configs/300w.toml --data $(MIRROR)/300w/trainset --out runs/300w --overwrite
	$(VENV)/bin/mmstn profile $(MODEL_300W) $(MIRROR)/300w/trainset -o data/300w-lp --workers 2 --overwrite
	$(VENV)/bin/mmstn train configs/300w-lp-finetune.toml --data $(MIRROR)/300w/trainset --data data/300w-lp --out runs/300w-lp-finetune --overwrite
	$(VENV)/bin/mmstn train configs/300w-lp-refine.toml --data $(MIRROR)/300w/trainset --data data/300w-lp --out runs/300w-lp-refine --overwrite
	$(VENV)/bin/mmstn train configs/300w-lp-wing.toml --data $(MIRROR)/300w/trainset --data data/300w-lp --out runs/300w-lp-wing --overwrite
	$(VENV)/bin/mmstn train configs/300w-lp-wing-deep.toml --data $(MIRROR)/300w/trainset --data data/300w-lp --out runs/300w-lp-wing-deep --overwrite
	$(VENV)/bin/mmstn train configs/300w-lp-wing-deep2.toml --data $(MIRROR)/300w/trainset --data data/300w-lp --out runs/300w-lp-wing-deep2 --overwrite
	$(VENV)/bin/mmstn train configs/300w-lp-wing-deep3.toml --data $(MIRROR)/300w/trainset --data data/300w-lp --out runs/300w-lp-wing-deep3 --overwrite
	$(VENV)/bin/mmstn train configs/300w-lp-wing-deep4.toml --data $(MIRROR)/300w/trainset --data data/300w-lp --out runs/300w-lp-wing-deep4 --overwrite
	$(VENV)/bin/mmstn profile $(MODEL_300W) $(MIRROR)/300w/trainset -o data/300w-lp-s1 --seed 1 --workers 2 --overwrite
	$(VENV)/bin/mmstn train configs/300w-lp-wing-deep5.toml --data $(MIRROR)/300w/trainset --data data/300w-lp --data data/300w-lp-s1 --out runs/300w-lp-wing-deep5 --overwrite
	$(VENV)/bin/mmstn train configs/300w-lp-wing-deep6.toml --data $(MIRROR)/300w/trainset --data data/300w-lp --data data/300w-lp-s1 --out runs/300w-lp-wing-deep6 --overwrite
	$(PY) -m mmstn_runtime.learning.shipped runs/300w-lp-wing-deep6/best.pt weights/mmstn-300w-sfm.pt

# A wheel that carries the shipped localiser and its model as package data (their terms:
# mmstn_runtime/resources/README.md), into dist/.
RESOURCES := mmstn_runtime/resources
wheel: $(MODEL_300W) $(STAMP)
	cp weights/mmstn-300w-sfm.pt $(MODEL_300W) $(RESOURCES)/
	$(PY) -m pip wheel -q --no-deps --no-build-isolation -w dist .

test: $(STAMP)
	$(PY) -m pytest -q

FACES ?= ../shared/data/faces
DEMO_PHOTOS := image_0010.png einstein.jpg breakingbad.jpg takeo.ppm

# preview PNGs of the model, `mmstn fit` on the four photos as one batch (manual landmarks),
# then the same from detected landmarks (the extra `detect`, installed by the venv stamp)
demo: $(MODEL)
	$(VENV)/bin/mmstn-assets preview $(MODEL) -o $(BUILD)/preview
	$(VENV)/bin/mmstn fit $(MODEL) $(foreach p,$(DEMO_PHOTOS),--image $(FACES)/$(p) --landmarks $(FACES)/$(basename $(p)).pts) --out $(BUILD)/demo
	$(VENV)/bin/mmstn fit $(MODEL) $(foreach p,$(DEMO_PHOTOS),--image $(FACES)/$(p)) --detect --out $(BUILD)/demo-detected

# every benchmark at a few-minute size, each with its same-run baseline; one table with the commit
bench: $(STAMP) $(MODEL) $(MODEL_300W)
	$(PY) bench/run_all.py --out bench/results.md

lint: $(STAMP)
	$(PY) -m pyflakes mmstn_assets mmstn_runtime data_recipes tests bench

clean:
	rm -rf $(BUILD)
