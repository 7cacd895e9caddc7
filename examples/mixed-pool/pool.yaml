# One pool, three kinds of expert (examples/mixed-pool/README.md):
#   - mw_articulate, mw_generalist: LoRA adapters on MoIRA's own Meta-World backbone (the built-in pool's files);
#   - act_reach: a LeRobot ACT policy with a PEFT LoRA adapter on it (make_lerobot_expert.py built both);
#   - remote_push: an openpi-protocol websocket server (here `moira serve --pool metaworld`), MoIRA its client.
# Relative paths are relative to this file. Every expert answers (4, 4) action chunks.
name: mixed-example
description: 'Meta-World: local adapters, a LeRobot policy with an adapter and a remote policy server in one pool'
backbone:
  kind: metaworld-mlp
  path: ../../src/moira/experts/pools/metaworld/backbone.safetensors
  sha256: 75df19b3fe8bfa7c707cc18acb2e0dc8f1247abc0b96127ee8b233b5eea6d3a1
  config: {state_dim: 39, action_dim: 4, text_dim: 384, text_proj: 64, hidden: 256, horizon: 4}
fallback: mw_generalist
routing:
  router: embedding
  descriptions: examples
experts:
- id: mw_articulate
  name: Articulated open/close specialist (local adapter)
  descriptions:
    simple: opens and closes doors, drawers, windows and faucets
    abstract: changes the state of hinged, sliding or rotating fixtures between open and closed
  examples: [open the door by pulling its handle, pull the drawer open, push the drawer closed, slide the window open]
  tasks: [door-open-v3, drawer-open-v3, drawer-close-v3, window-open-v3]
  adapter:
    path: ../../src/moira/experts/pools/metaworld/adapters/mw_articulate
    sha256: 5729539b3a911a2118c525b9b5ad0735923f294e9f55c1d3efbaa62f2a626b57
- id: act_reach
  name: Reaching specialist (LeRobot ACT + LoRA)
  descriptions:
    simple: moves the gripper to a goal point in the air
    abstract: relocates the end effector to a target position without touching anything
  examples: [reach the goal position with the gripper, move the gripper to the goal point]
  tasks: [reach-v3]
  policy:
    kind: lerobot
    path: lerobot/act-base
    adapter:
      path: lerobot/act-reach
      sha256: b620941bc5811397300a574c89363819107952f2a2fb2b493973ed4c40fd6e93
    # ACT needs an environment state (or an image): the Meta-World observation feeds both its state inputs.
    inputs: {observation.environment_state: observation/state}
- id: remote_push
  name: Pushing specialist (remote policy server)
  descriptions:
    simple: pushes or slides a puck or plate across the table to a target
    abstract: drives an object across the table surface by contact without lifting it
  examples: [push the puck to the goal, slide the plate into the goal, push the puck backwards to the goal]
  tasks: [push-v3, plate-slide-v3, push-back-v3]
  policy:
    kind: remote
    url: ws://127.0.0.1:8000
    token: $MOIRA_REMOTE_TOKEN
    timeout_s: 10
- id: mw_generalist
  name: Joint generalist (local adapter)
  descriptions:
    simple: does any Meta-World tabletop task
    abstract: a single policy tuned on every skill at once, used when no specialist clearly fits the instruction
  adapter:
    path: ../../src/moira/experts/pools/metaworld/adapters/mw_generalist
    sha256: 9ed7f23c3ed47804cd89a25d3e123d8e5fe8df6af9f9befb76eac5eb2f681daf
