# Hand-written, meaning-preserving rephrasings of the LIBERO task instructions (the "perturbed" task
# set, in the spirit of Table 3 of the MoIRA paper). Keyed by the task id (the .bddl file stem).
#
# Rules they were written by: change verbs, word order and synonyms; keep every object, every
# location and every relation of the original (Task.language) instruction; never just shuffle words.
# They are test data: they were written before the experts' descriptions and must not be tuned to
# make a router look good.

# --- libero_spatial: the same black bowl, picked from different places, always onto the plate ---
pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate:
  - grab the black bowl that sits between the plate and the ramekin and set it on the plate
  - take the black bowl located between the ramekin and the plate and put it onto the plate
  - lift the black bowl from the gap between the plate and the ramekin, then place it on top of the plate
pick_up_the_black_bowl_from_table_center_and_place_it_on_the_plate:
  - grab the black bowl in the middle of the table and put it on the plate
  - take the black bowl from the center of the table and set it onto the plate
  - move the black bowl at the table's center over onto the plate
pick_up_the_black_bowl_in_the_top_drawer_of_the_wooden_cabinet_and_place_it_on_the_plate:
  - take the black bowl out of the wooden cabinet's top drawer and put it on the plate
  - retrieve the black bowl from the top drawer of the wooden cabinet and set it on the plate
  - grab the black bowl inside the uppermost drawer of the wooden cabinet and place it onto the plate
pick_up_the_black_bowl_next_to_the_cookie_box_and_place_it_on_the_plate:
  - grab the black bowl beside the cookie box and put it on the plate
  - take the black bowl that is next to the box of cookies and set it on the plate
  - place the black bowl sitting adjacent to the cookie box onto the plate
pick_up_the_black_bowl_next_to_the_plate_and_place_it_on_the_plate:
  - grab the black bowl beside the plate and put it on the plate
  - take the black bowl sitting next to the plate and set it on top of the plate
  - move the black bowl that is adjacent to the plate onto the plate
pick_up_the_black_bowl_next_to_the_ramekin_and_place_it_on_the_plate:
  - grab the black bowl beside the ramekin and put it on the plate
  - take the black bowl sitting next to the ramekin and set it onto the plate
  - place the black bowl that is adjacent to the ramekin on the plate
pick_up_the_black_bowl_on_the_cookie_box_and_place_it_on_the_plate:
  - grab the black bowl sitting on top of the cookie box and put it on the plate
  - take the black bowl off the cookie box and set it on the plate
  - lift the black bowl resting on the box of cookies and place it onto the plate
pick_up_the_black_bowl_on_the_ramekin_and_place_it_on_the_plate:
  - grab the black bowl on top of the ramekin and put it on the plate
  - take the black bowl off the ramekin and set it onto the plate
  - lift the black bowl resting on the ramekin and place it on the plate
pick_up_the_black_bowl_on_the_stove_and_place_it_on_the_plate:
  - grab the black bowl on the stove and put it on the plate
  - take the black bowl off the stove and set it onto the plate
  - place the black bowl that is sitting on the stove on the plate
pick_up_the_black_bowl_on_the_wooden_cabinet_and_place_it_on_the_plate:
  - grab the black bowl on top of the wooden cabinet and put it on the plate
  - take the black bowl off the wooden cabinet and set it onto the plate
  - lift the black bowl resting on the wooden cabinet and place it on the plate

# --- libero_object: one grocery item into the basket ---
pick_up_the_alphabet_soup_and_place_it_in_the_basket:
  - grab the alphabet soup and put it into the basket
  - lift the alphabet soup and set it inside the basket
  - place the alphabet soup in the basket
pick_up_the_bbq_sauce_and_place_it_in_the_basket:
  - grab the bbq sauce and drop it into the basket
  - take the barbecue sauce and put it in the basket
  - put the bbq sauce inside the basket
pick_up_the_butter_and_place_it_in_the_basket:
  - grab the butter and put it into the basket
  - take the butter and set it inside the basket
  - move the butter into the basket
pick_up_the_chocolate_pudding_and_place_it_in_the_basket:
  - grab the chocolate pudding and put it in the basket
  - take the chocolate pudding and drop it into the basket
  - place the chocolate pudding inside the basket
pick_up_the_cream_cheese_and_place_it_in_the_basket:
  - grab the cream cheese and put it into the basket
  - lift the cream cheese and set it in the basket
  - move the cream cheese over to the basket and drop it inside
pick_up_the_ketchup_and_place_it_in_the_basket:
  - grab the ketchup and put it in the basket
  - take the ketchup bottle and set it inside the basket
  - place the ketchup into the basket
pick_up_the_milk_and_place_it_in_the_basket:
  - grab the milk and put it into the basket
  - take the milk carton and place it in the basket
  - put the milk inside the basket
pick_up_the_orange_juice_and_place_it_in_the_basket:
  - grab the orange juice and drop it in the basket
  - take the orange juice and set it inside the basket
  - move the orange juice into the basket
pick_up_the_salad_dressing_and_place_it_in_the_basket:
  - grab the salad dressing and put it into the basket
  - take the salad dressing bottle and place it in the basket
  - put the salad dressing inside the basket
pick_up_the_tomato_sauce_and_place_it_in_the_basket:
  - grab the tomato sauce and put it in the basket
  - take the tomato sauce and drop it into the basket
  - place the tomato sauce inside the basket

# --- libero_goal: different goals in one kitchen scene ---
open_the_middle_drawer_of_the_cabinet:
  - pull open the cabinet's middle drawer
  - open the cabinet drawer that is in the middle
  - slide the middle drawer of the cabinet open
open_the_top_drawer_and_put_the_bowl_inside:
  - pull open the top drawer and place the bowl in it
  - open the uppermost drawer, then put the bowl into it
  - slide the top drawer open and set the bowl inside
push_the_plate_to_the_front_of_the_stove:
  - slide the plate to the front of the stove
  - shove the plate forward so it ends up in front of the stove
  - move the plate by pushing it to the stove's front
put_the_bowl_on_the_plate:
  - place the bowl onto the plate
  - set the bowl on top of the plate
  - move the bowl onto the plate
put_the_bowl_on_the_stove:
  - place the bowl on the stove
  - set the bowl on top of the stove
  - move the bowl onto the stove
put_the_bowl_on_top_of_the_cabinet:
  - place the bowl on the cabinet's top
  - set the bowl up on top of the cabinet
  - move the bowl onto the top of the cabinet
put_the_cream_cheese_in_the_bowl:
  - place the cream cheese into the bowl
  - drop the cream cheese inside the bowl
  - move the cream cheese into the bowl
put_the_wine_bottle_on_the_rack:
  - place the wine bottle on the rack
  - set the bottle of wine onto the rack
  - move the wine bottle to the rack
put_the_wine_bottle_on_top_of_the_cabinet:
  - place the wine bottle on the top of the cabinet
  - set the bottle of wine up on the cabinet's top
  - move the wine bottle onto the top of the cabinet
turn_on_the_stove:
  - switch on the stove
  - activate the stove
  - power on the stove

# --- libero_10: long-horizon tasks with two sub-goals ---
KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it:
  - switch on the stove and then place the moka pot on it
  - turn the stove on, then set the moka pot on top of it
  - put the moka pot on the stove after turning the stove on
KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it:
  - place the black bowl into the cabinet's bottom drawer and then shut the drawer
  - set the black bowl inside the bottom drawer of the cabinet, then close that drawer
  - put the black bowl in the lowest drawer of the cabinet and shut it
KITCHEN_SCENE6_put_the_yellow_and_white_mug_in_the_microwave_and_close_it:
  - place the yellow and white mug inside the microwave and shut the microwave
  - set the yellow-and-white mug into the microwave, then close the microwave door
  - put the yellow and white mug into the microwave and then shut it
KITCHEN_SCENE8_put_both_moka_pots_on_the_stove:
  - place both of the moka pots on the stove
  - set the two moka pots onto the stove
  - move each of the two moka pots onto the stove
LIVING_ROOM_SCENE1_put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket:
  - place the alphabet soup and the cream cheese box into the basket
  - move both the box of cream cheese and the alphabet soup into the basket
  - put the alphabet soup in the basket, and put the cream cheese box in it too
LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket:
  - place the alphabet soup and the tomato sauce into the basket
  - move both the tomato sauce and the alphabet soup into the basket
  - put the alphabet soup in the basket and the tomato sauce as well
LIVING_ROOM_SCENE2_put_both_the_cream_cheese_box_and_the_butter_in_the_basket:
  - place the cream cheese box and the butter into the basket
  - move both the butter and the box of cream cheese into the basket
  - put the cream cheese box in the basket, then the butter too
LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate_and_put_the_yellow_and_white_mug_on_the_right_plate:
  - place the white mug on the left plate and the yellow and white mug on the right plate
  - set the yellow and white mug on the right plate and the white mug on the left plate
  - put the white mug onto the plate on the left, then the yellow-and-white mug onto the plate on the right
LIVING_ROOM_SCENE6_put_the_white_mug_on_the_plate_and_put_the_chocolate_pudding_to_the_right_of_the_plate:
  - place the white mug on the plate, then put the chocolate pudding to the plate's right
  - set the white mug onto the plate and place the chocolate pudding on the right side of the plate
  - put the chocolate pudding to the right of the plate and the white mug on the plate
STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_back_compartment_of_the_caddy:
  - grab the book and put it in the caddy's back compartment
  - take the book and place it into the rear compartment of the caddy
  - pick the book up and set it in the back compartment of the caddy
