name: none
budget: 2000
