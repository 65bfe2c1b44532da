# needs `pip install -e ".[tensorboard]"`
name: tensorboard
