"""pyproject.toml declares what the package imports, with floors; requirements.lock pins inside them."""

import ast
import importlib.util
import sys
from importlib.metadata import packages_distributions
from pathlib import Path

from packaging.version import Version

REPO = Path(__file__).resolve().parents[1]


def _floors_module():
    spec = importlib.util.spec_from_file_location("floors", REPO / "scripts" / "floors.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


floors = _floors_module()
# modules the host process provides, imported only by the plugin that runs inside it: AlpaSim's driver
# service loads integrations/alpasim/plugin.py (and serve.py launches it); AlpaSim is not on PyPI
HOST_PROVIDED = {"alpasim_driver": REPO / "flashdrive_train" / "integrations" / "alpasim"}


# extras a user installs for one feature: the package imports them inside the functions that need them
FEATURE_EXTRAS = ("quant", "w4a8_fp8")
# modules of extras that install only on a CUDA machine, so this one cannot map them to their wheel
CUDA_ONLY = {"fbgemm_gpu": "fbgemm-gpu-genai"}


def _module_level(tree: ast.AST):
    """The nodes of a module outside its function bodies."""
    for node in ast.iter_child_nodes(tree):
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield node
            yield from _module_level(node)


def _imported_top_modules(package: Path, module_level: bool = False) -> dict[str, set[Path]]:
    """Top-level names of every import in the package (function-local ones too, unless
    ``module_level``), with the files that import each."""
    names: dict[str, set[Path]] = {}
    for file in package.rglob("*.py"):
        tree = ast.parse(file.read_text(), str(file))
        for node in _module_level(tree) if module_level else ast.walk(tree):
            if isinstance(node, ast.Import):
                found = {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                found = {node.module.split(".")[0]}
            else:
                continue
            for name in found - set(sys.stdlib_module_names) - {"flashdrive_train"}:
                names.setdefault(name, set()).add(file)
    return names


def test_every_third_party_import_of_the_package_is_a_declared_dependency():
    """contract: each module flashdrive_train imports comes from a distribution in project.dependencies
    (huggingface_hub was imported but not declared), or from a feature extra (torchao: quant) and then
    only inside a function; a host-provided module only inside its plugin."""
    pyproject = REPO / "pyproject.toml"
    declared = {floors.normalize(r.name) for r in floors.declared(pyproject, extras=())}
    optional = {floors.normalize(r.name) for r in floors.declared(pyproject, extras=FEATURE_EXTRAS)}
    optional -= declared
    providers = packages_distributions()
    at_module_level = _imported_top_modules(REPO / "flashdrive_train", module_level=True)
    undeclared, eager = {}, {}
    for module, files in sorted(_imported_top_modules(REPO / "flashdrive_train").items()):
        if module in HOST_PROVIDED:
            outside = sorted(str(f) for f in files if HOST_PROVIDED[module] not in f.parents)
            assert not outside, f"{module} is provided by its host only inside its plugin: {outside}"
            continue
        dists = {floors.normalize(d) for d in providers.get(module, [CUDA_ONLY.get(module, module)])}
        if dists & optional and module in at_module_level:
            eager[module] = sorted(str(f) for f in at_module_level[module])
        elif not dists & (declared | optional):
            undeclared[module] = sorted(dists)
    assert not undeclared, f"imported by flashdrive_train but not in pyproject's dependencies: {undeclared}"
    assert not eager, f"a feature extra's module imported at module level (every user would need it): {eager}"
    assert "torchao" in optional  # the quant extra is seen as one


def test_floors_are_the_highest_bound_per_name_and_the_features_the_code_needs():
    """contract: --floors pins each direct dependency at its highest '>=' bound over dependencies and
    the dev extra; lightning >= 2.6 (fit(weights_only)), torch >= 2.7 (recompile_limit), transformers
    >= 5.24 (Qwen3-VL's cache= keyword), huggingface_hub declared."""
    got = floors.floors(floors.declared(REPO / "pyproject.toml"))
    assert got["lightning"] >= Version("2.6")
    assert got["torch"] >= Version("2.7")
    assert got["transformers"] >= Version("5.24")
    assert got["huggingface-hub"] == Version("1.31")  # the dev extra's floor wins over the package's 0.36
    assert got["filelock"] >= Version("3.12")
    torch = next(r for r in floors.declared(REPO / "pyproject.toml", ()) if r.name == "torch")
    assert torch.specifier.contains("2.13.0")  # the local CPU build stays inside the range


def test_a_dependency_without_a_floor_is_refused(tmp_path):
    """contract: a direct dependency with no '>=' bound is named, not silently left unpinned."""
    (tmp_path / "pyproject.toml").write_text('[project]\nname = "x"\ndependencies = ["numpy"]\n')
    try:
        floors.floors(floors.declared(tmp_path / "pyproject.toml"))
    except SystemExit as err:
        assert "numpy" in str(err) and "'>='" in str(err)
    else:
        raise AssertionError("a dependency without a floor was accepted")


def test_lock_pins_every_direct_dependency_inside_its_declared_range():
    """contract: requirements.lock holds each direct dependency (torch aside: install.sh installs it)
    at one version that pyproject's range admits, so the default install is the tested set."""
    locked = {}
    for line in (REPO / "requirements.lock").read_text().splitlines():
        if line and not line.startswith("#"):
            name, _, version = line.partition("==")
            locked[floors.normalize(name)] = Version(version)
    for req in floors.declared(REPO / "pyproject.toml"):
        name = floors.normalize(req.name)
        if name in floors.KEEP_INSTALLED:
            assert name not in locked, f"requirements.lock pins {name}; install.sh installs it first"
            continue
        assert name in locked, f"requirements.lock lacks {name}"
        assert req.specifier.contains(locked[name], prereleases=True), f"{name}=={locked[name]} not in {req}"


def test_the_engine_and_the_training_steps_import_nothing_the_gpu_image_lacks():
    """contract: scripts/gpu_check.sh runs on an image with torch, lightning, transformers, safetensors
    and pyarrow plus the carried pure-Python wheels (scripts/gpu_wheels.sh): the engine, the bench and
    the jobs' training modules (the memory check's steps) import none of what it lacks."""
    import subprocess

    # (scipy comes in through Lightning's torchmetrics where it is installed: the image's own business)
    lacking = ["datasets", "av", "torchao", "wandb", "dflash", "physical_ai_av", "pandas"]
    code = (
        "import sys; sys.path.insert(0, 'scripts');"
        "import flashdrive_train.inference.engine, flashdrive_train.inference.scoring, bench_engine;"
        "import flashdrive_train.jobs.streaming_ft, flashdrive_train.jobs.drafter;"
        f"print(sorted(m for m in {lacking!r} if m in sys.modules))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "[]", done.stdout
