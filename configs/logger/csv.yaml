name: csv
progress: true
