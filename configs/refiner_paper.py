"""The refiner at MegaPose's size (configs/paper.py's `refiner`: ResNet-34, 4 views with normals, 240 x 320)
trained with MegaPose's recipe (`refiner_train`) on MegaPose-GSO:

  python train_refiner.py --config configs/refiner_paper.py --workdir runs/refiner \
    --config.refiner_train.dataset_dir=MEGAPOSE_GSO
"""
from configs import paper


def get_config(arg=None):
  return paper.get_config(arg)
