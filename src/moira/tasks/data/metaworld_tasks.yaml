# Meta-World v3 (metaworld 3.1.1): the 50 environments, grouped into four skill families.
# `instruction` is written by us (Meta-World ships no language); `perturbed` are meaning-preserving
# rephrasings (the perturbed task set). `held_out` tasks are trained by no adapter.
families:
  articulate: "open or close an articulated fixture: doors, drawers, windows, faucets, lids, locks"
  press: "press, pull or turn a control: buttons, handles, levers, dials"
  grasp: "grasp an object or tool and carry, place, insert or extract it"
  push: "move the gripper or push and slide an object along the table to a target"
tasks:
  # -- articulate ------------------------------------------------------------------------------
  - id: door-open-v3
    family: articulate
    instruction: open the door by pulling its handle
    perturbed: [swing the door open using the handle, pull the handle so the door opens]
  - id: door-close-v3
    family: articulate
    instruction: close the open door
    perturbed: [push the door until it is shut, swing the door closed]
  - id: drawer-open-v3
    family: articulate
    instruction: pull the drawer open
    perturbed: [open the drawer by pulling it out, slide the drawer outwards to open it]
  - id: drawer-close-v3
    family: articulate
    instruction: push the drawer closed
    perturbed: [close the drawer by pushing it in, slide the drawer shut]
  - id: window-open-v3
    family: articulate
    instruction: slide the window open
    perturbed: [open the window by sliding it sideways, push the window pane to open it]
  - id: window-close-v3
    family: articulate
    held_out: true
    instruction: slide the window closed
    perturbed: [close the window by sliding it back, shut the sliding window]
  - id: faucet-open-v3
    family: articulate
    instruction: turn the faucet handle to open the tap
    perturbed: [rotate the tap handle to turn the water on, open the faucet by turning its handle]
  - id: faucet-close-v3
    family: articulate
    instruction: turn the faucet handle to close the tap
    perturbed: [rotate the tap handle to turn the water off, close the faucet by turning its handle back]
  - id: box-close-v3
    family: articulate
    instruction: pick up the lid and close the box with it
    perturbed: [put the lid onto the box to shut it, cover the box by placing its lid on top]
  - id: door-lock-v3
    family: articulate
    instruction: turn the lock knob to lock the door
    perturbed: [lock the door by rotating its knob, rotate the door's lock until it is locked]
  - id: door-unlock-v3
    family: articulate
    instruction: turn the lock knob to unlock the door
    perturbed: [unlock the door by rotating its knob, rotate the door's lock until it is unlocked]
  # -- press -----------------------------------------------------------------------------------
  - id: button-press-v3
    family: press
    instruction: press the button on the front of the box
    perturbed: [push the button facing you, push in the front button]
  - id: button-press-topdown-v3
    family: press
    instruction: press the button down from above
    perturbed: [push the top button downwards, press down on the button from the top]
  - id: button-press-topdown-wall-v3
    family: press
    instruction: press the button down from above behind the wall
    perturbed: [push the top button downwards past the wall, reach over the wall and press the button down]
  - id: button-press-wall-v3
    family: press
    held_out: true
    instruction: press the front button behind the wall
    perturbed: [push the button facing you past the small wall, reach around the wall and push in the button]
  - id: coffee-button-v3
    family: press
    instruction: press the button on the coffee machine
    perturbed: [push the coffee machine's button, start the coffee machine by pressing its button]
  - id: handle-press-v3
    family: press
    instruction: press the handle down
    perturbed: [push the handle downwards, push down on the handle]
  - id: handle-press-side-v3
    family: press
    instruction: press the handle down from the side
    perturbed: [push the side handle downwards, push down on the handle from the side]
  - id: handle-pull-v3
    family: press
    instruction: pull the handle up
    perturbed: [lift the handle upwards, raise the handle by pulling it]
  - id: handle-pull-side-v3
    family: press
    instruction: pull the handle up from the side
    perturbed: [lift the side handle upwards, raise the handle from the side by pulling it]
  - id: lever-pull-v3
    family: press
    instruction: pull the lever up
    perturbed: [raise the lever, lift the lever upwards]
  - id: dial-turn-v3
    family: press
    instruction: turn the dial
    perturbed: [rotate the dial, twist the knob of the dial around]
  # -- grasp -----------------------------------------------------------------------------------
  - id: pick-place-v3
    family: grasp
    instruction: pick up the puck and place it at the goal
    perturbed: [grab the puck and put it down at the target, lift the puck and set it on the goal position]
  - id: pick-place-wall-v3
    family: grasp
    held_out: true
    instruction: pick up the puck and place it at the goal behind the wall
    perturbed: [grab the puck and put it down at the target past the wall, lift the puck over the wall and set it on the goal]
  - id: pick-out-of-hole-v3
    family: grasp
    instruction: pick the puck out of the hole
    perturbed: [lift the puck up out of the hole, take the puck out of the hole]
  - id: bin-picking-v3
    family: grasp
    instruction: move the cube from one bin into the other bin
    perturbed: [pick the block out of the first bin and drop it in the second, transfer the cube between the two bins]
  - id: shelf-place-v3
    family: grasp
    instruction: pick up the block and place it on the shelf
    perturbed: [grab the cube and put it onto the shelf, lift the block and set it on the shelf]
  - id: basketball-v3
    family: grasp
    instruction: pick up the ball and dunk it into the basket
    perturbed: [grab the basketball and drop it through the hoop, put the ball into the basket]
  - id: assembly-v3
    family: grasp
    instruction: pick up the nut and fit it onto the peg
    perturbed: [grab the ring and slide it down over the peg, put the nut onto the peg]
  - id: disassemble-v3
    family: grasp
    instruction: pick the nut up off the peg
    perturbed: [lift the ring off the peg, remove the nut from the peg]
  - id: hammer-v3
    family: grasp
    instruction: pick up the hammer and hammer the nail in
    perturbed: [grab the hammer and drive the nail into the wall, use the hammer to knock the nail in]
  - id: peg-insert-side-v3
    family: grasp
    instruction: pick up the peg and insert it into the hole from the side
    perturbed: [grab the peg and push it sideways into the hole, put the peg into the side hole]
  - id: peg-unplug-side-v3
    family: grasp
    instruction: pull the peg out of the side hole
    perturbed: [unplug the peg from the hole sideways, grab the peg and pull it out of the hole]
  - id: stick-pull-v3
    family: grasp
    instruction: pick up the stick and use it to pull the container
    perturbed: [grab the stick and drag the thermos with it, use the stick to pull the bottle towards the goal]
  - id: stick-push-v3
    family: grasp
    instruction: pick up the stick and use it to push the container
    perturbed: [grab the stick and shove the thermos with it, use the stick to push the bottle towards the goal]
  # -- push ------------------------------------------------------------------------------------
  - id: reach-v3
    family: push
    instruction: reach the goal position with the gripper
    perturbed: [move the gripper to the target point, bring the hand to the goal location]
  - id: reach-wall-v3
    family: push
    instruction: reach the goal position behind the wall with the gripper
    perturbed: [move the gripper over the wall to the target point, bring the hand past the wall to the goal location]
  - id: push-v3
    family: push
    instruction: push the puck to the goal
    perturbed: [slide the puck over to the target, shove the puck onto the goal position]
  - id: push-back-v3
    family: push
    instruction: push the puck backwards to the goal
    perturbed: [slide the puck away from you to the target, shove the puck back onto the goal position]
  - id: push-wall-v3
    family: push
    held_out: true
    instruction: push the puck around the wall to the goal
    perturbed: [slide the puck past the wall to the target, shove the puck around the obstacle onto the goal]
  - id: plate-slide-v3
    family: push
    instruction: slide the plate into the goal
    perturbed: [push the plate forward into the net, shove the plate into the target slot]
  - id: plate-slide-side-v3
    family: push
    instruction: slide the plate sideways into the goal
    perturbed: [push the plate sideways into the net, shove the plate to the side into the target slot]
  - id: plate-slide-back-v3
    family: push
    instruction: slide the plate back out of the goal
    perturbed: [pull the plate back out of the net, drag the plate out of the target slot towards you]
  - id: plate-slide-back-side-v3
    family: push
    instruction: slide the plate sideways back out of the goal
    perturbed: [pull the plate sideways out of the net, drag the plate to the side out of the target slot]
  - id: coffee-push-v3
    family: push
    instruction: push the mug under the coffee machine
    perturbed: [slide the cup beneath the coffee machine's spout, shove the mug into the coffee machine]
  - id: coffee-pull-v3
    family: push
    instruction: pull the mug out from the coffee machine
    perturbed: [drag the cup away from the coffee machine, slide the mug out from under the spout]
  - id: soccer-v3
    family: push
    instruction: kick the ball into the goal
    perturbed: [push the soccer ball into the net, shove the ball into the goal]
  - id: sweep-v3
    family: push
    instruction: sweep the puck off the table edge
    perturbed: [push the puck sideways off the table, slide the puck over the edge of the table]
  - id: sweep-into-v3
    family: push
    instruction: sweep the puck into the hole
    perturbed: [push the puck into the hole in the table, slide the puck until it drops into the hole]
  - id: hand-insert-v3
    family: push
    instruction: push the block into the hole with the gripper
    perturbed: [slide the cube into the hole in the table, move the block over the hole and push it in]
