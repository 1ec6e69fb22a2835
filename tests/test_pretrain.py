"""python -m sb3_spaars.skills.pretrain: reads the dataset through load_dataset and saves a loadable, frozen model."""

import json

import pytest

from sb3_spaars.skills import CVAE, OPAL, SkillModel
from sb3_spaars.skills.pretrain import main as pretrain_main
from test_data import write_d4rl_hdf5


@pytest.fixture
def hopper_hdf5(isolated_data_dirs):
    folder = isolated_data_dirs / "home" / ".d4rl" / "datasets"
    folder.mkdir(parents=True)
    write_d4rl_hdf5(folder / "hopper_medium-v2.hdf5", n=2000, episode_len=100)
    return folder


def test_pretrain_cvae_writes_model_and_report(hopper_hdf5, tmp_path):
    out = tmp_path / "cvae.pt"
    args = ["hopper-medium", "--model", "cvae", "--steps", "60", "--batch-size", "64", "--hidden", "16", "-o", str(out)]
    assert pretrain_main(args) == 0
    model = SkillModel.load(out)
    assert isinstance(model, CVAE) and model.latent_dim == 2 and model.frozen
    record = json.loads(out.with_suffix(".json").read_text())
    assert record["dataset"]["source"] == "d4rl-hdf5" and record["task_id"] == "hopper-medium"
    assert len(record["report"]["kl_per_dim"]) == 2 and record["report"]["epsilon_rec"] > 0
    assert "commit" in record
    before = out.read_bytes()
    assert pretrain_main(args) == 2  # refuses to overwrite
    assert out.read_bytes() == before


def test_pretrain_opal_uses_episode_chunks(hopper_hdf5, tmp_path):
    out = tmp_path / "opal.pt"
    args = ["hopper-medium", "--model", "opal", "--horizon", "4", "--latent-dim", "3", "--steps", "20", "--batch-size", "32", "--hidden", "16",
            "--gru-hidden", "12", "--gru-layers", "1", "-o", str(out)]  # fmt: skip
    assert pretrain_main(args) == 0
    model = SkillModel.load(out)
    assert isinstance(model, OPAL) and model.horizon == 4
    assert (model.gru.hidden_size, model.gru.num_layers) == (12, 1) and model.config["gru_hidden"] == 12
    # 20 episodes of 99 kept steps give 20 * (99 - 4 + 1) chunks, 5% held out.
    assert json.loads(out.with_suffix(".json").read_text())["report"]["n_train"] + 96 == 20 * 96


def test_pretrain_rejects_a_latent_as_large_as_the_action(hopper_hdf5, tmp_path, capsys):
    assert pretrain_main(["hopper-medium", "--latent-dim", "3", "-o", str(tmp_path / "x.pt")]) == 2
    assert "latent_dim 3 >= action_dim 3" in capsys.readouterr().err
    assert pretrain_main(["hopper-medium", "--gru-hidden", "8", "-o", str(tmp_path / "x.pt")]) == 2
    assert "the CVAE has no GRU" in capsys.readouterr().err
    assert not (tmp_path / "x.pt").exists()
    assert pretrain_main(["hopper-mediun", "-o", str(tmp_path / "y.pt")]) == 2 and not (tmp_path / "y.pt").exists()
    assert "hopper-medium" in capsys.readouterr().err  # the unknown id's error names the closest one
