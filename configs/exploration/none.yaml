# no exploration bonus: the env's reward only
name: none
