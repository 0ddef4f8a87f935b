"""Record the episode of YoubotHandover's env card: ``python scripts/record_card_episode.py``.

The game has no exact optimum, so its card shows an episode of vanilla-UCT's untrained search
(the search of the stated reference, at far fewer simulations: this is a picture, not a result),
from the start that seed 0 draws, slip included. The run writes ``docs/img/youbot_handover_episode.npz``
(states, executed actions, the seed, the search's settings and the game's fingerprint, about 10 KB);
the docs build only renders it (``qcp_envs.cards.replayed_frames``), and
``tests/test_cards.py::test_the_recorded_youbot_episode_replays_through_the_dynamics`` replays it, so a
changed game fails until the episode is recorded again with this script.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

ENV_ID = "qcp/YoubotHandover-v0"
OUT = ROOT / "docs" / "img" / "youbot_handover_episode.npz"


def record(seed: int, n_simulations: int, out: pathlib.Path) -> None:
    import qcp_envs  # noqa: F401  (registers the ids)
    from baselines import make_agent
    from eval.runs import game_fingerprint

    agent = make_agent("vanilla-uct", ENV_ID, seed=seed, n_simulations=n_simulations)
    game = agent.game
    rng = np.random.default_rng(seed)
    state = game.initial_state(rng)
    states, executed = [state], []
    started = time.process_time()
    for _ in range(game.max_cycles):
        joint = agent.plan(state, rng)
        out_step = game.step(state, joint, rng)
        state = out_step.states[0]
        states.append(state)
        executed.append(out_step.executed[0])
        if out_step.terminated[0]:
            break
    success = bool(out_step.terminated[0])
    np.savez_compressed(out, states=np.asarray(states), executed=np.asarray(executed, dtype=np.int8), seed=seed,
                        n_simulations=n_simulations, success=success, fingerprint=game_fingerprint(ENV_ID),
                        algo="vanilla-uct")
    print(f"{out}: {len(executed)} steps, success {success}, "
          f"{out.stat().st_size / 1024:.1f} KB, {time.process_time() - started:.0f} CPU-s of search")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="the start's and the search's seed (a tuning seed)")
    parser.add_argument("--n-simulations", type=int, default=32, help="vanilla-UCT's simulations per agent and step")
    parser.add_argument("--out", type=pathlib.Path, default=OUT)
    args = parser.parse_args()
    record(args.seed, args.n_simulations, args.out)


if __name__ == "__main__":
    main()
