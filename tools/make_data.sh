#!/bin/sh
# The data sets the model card's commands read, rebuilt under runs/ (git-ignored, so lost with a machine):
#   tools/make_data.sh [train] [val] [eval]      (no argument: all three)
# train: runs/train_seqs (links: the 13 training sequences of tracking_train/ and boat1, wakeboard7), the generated
#        flights runs/synth_train10 (seeds 2000-2079, 10 fps) and runs/synth_train30 (1000-1039, 30 fps);
# val:   runs/val_real (links: person12_1, uavdt_S1606), runs/val_stretch (those 2x wide and 2x tall),
#        runs/synth_val10v (900200-900205) and runs/synth_val20(_otb) (900300-900319);
# eval:  runs/eval5 (links: the 5 evaluation-only sequences) and runs/synth_test10_otb (900100-900105 and 7).
# SHARED (default ../shared/data) is the shared data folder; flights already rendered are not rendered again.
set -eu
SHARED=${SHARED:-../shared/data}
TRAIN=${MAMBATRACK_TRAIN:-.venv/bin/mambatrack-train}
HELD_OUT="uav123_10fps_person12_1 uavdt_S1606"
link() { mkdir -p "$2" && ln -sfn "$(realpath "$1")" "$2/$(basename "$1")"; }
for folder in tracking tracking_train tracking_eval; do
  [ -d "$SHARED/$folder" ] || { echo "make_data.sh: $SHARED/$folder not found; set SHARED to the shared data folder" >&2; exit 2; }
done
for group in ${@:-train val eval}; do
  case $group in
    train)
      for s in "$SHARED"/tracking_train/*; do
        case " $HELD_OUT " in *" $(basename "$s") "*) ;; *) link "$s" runs/train_seqs;; esac
      done
      link "$SHARED/tracking/uav123_10fps_boat1" runs/train_seqs
      link "$SHARED/tracking/uav123_10fps_wakeboard7" runs/train_seqs
      $TRAIN render runs/synth_train10 --seeds 2000:2080 --fps 10 --target random
      $TRAIN render runs/synth_train30 --seeds 1000:1040;;
    val)
      for n in $HELD_OUT; do link "$SHARED/tracking_train/$n" runs/val_real; done
      $TRAIN stretch runs/val_real runs/val_stretch
      $TRAIN render runs/synth_val10v --seeds 900200:900206 --fps 10
      $TRAIN render runs/synth_val20 --seeds 900300:900320 --fps 10 --export runs/synth_val20_otb;;
    eval)
      for s in "$SHARED/tracking/dtb70_Surfing06" "$SHARED/tracking/otb_Crossing" "$SHARED"/tracking_eval/*; do
        link "$s" runs/eval5
      done
      $TRAIN render runs/synth_test10 --seeds 900100:900106 --fps 10 --target vehicle
      $TRAIN render runs/synth_test10 --seeds 7:8 --fps 10 --target vehicle --export runs/synth_test10_otb;;
    *) echo "tools/make_data.sh: unknown group '$group' (train, val or eval)" >&2; exit 2;;
  esac
done
