import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Tests use tiny tensors: one intra-op thread is faster than two, and far faster on a
    shared 2-core machine. The previous setting is restored afterwards."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# One env per scenario per test module (building one compiles the scene and its renderer).
@pytest.fixture(scope="module")
def vi_env():
    from envs.tactile_push import TactilePushEnv

    env = TactilePushEnv("visually_identical")
    yield env
    env.close()


@pytest.fixture(scope="module")
def occluded_env():
    """The visually identical scenario with the camera hidden from the first contact on."""
    from envs.tactile_push import TactilePushEnv

    env = TactilePushEnv("visually_identical", occlusion="after_contact")
    yield env
    env.close()


@pytest.fixture(scope="module")
def hh_env():
    from envs.tactile_push import TactilePushEnv

    env = TactilePushEnv("household")
    yield env
    env.close()
