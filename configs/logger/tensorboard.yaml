# needs `pip install -e ".[tensorboard]"`
name: tensorboard
progress: true
