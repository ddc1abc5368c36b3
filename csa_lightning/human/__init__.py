"""Human in the loop on the lander: fly it with the copilot, record every session, replay it.

* `play`      - `python -m csa_lightning play --config conf/lander.yaml`: a pygame window using the
                gymnasium lander's own renderer, keyboard / gamepad as the pilot, live alpha control.
* `replay`    - `python -m csa_lightning replay <session>`: a recorded session to a video and TensorBoard.
* `session`   - the recording format (a TensorDict memmap in the project's dataset layout + metadata).
* `cockpit`   - the pygame-free core both frontends share: env, copilot at the live alpha, recorder.
* `scripted_human` - a reproducible stand-in for a person (the heuristic expert with a reaction
                delay and keyboard quantisation) that writes sessions for tests and the recorded pilot.

Nothing is imported here: `import csa_lightning.human.session` (what the recorded pilot needs) must
not pull in pygame, torch models or the pipeline.
"""
