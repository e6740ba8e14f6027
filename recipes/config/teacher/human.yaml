# A person labels in the browser: the run prints the page's URL at each round.
kind: human
timeout_s: 900               # longest wait for a round's answers, then go on with what came
answers_per_query: 1         # people who answer each query
host: 127.0.0.1              # anything else needs a token
port: 8765                   # 0 picks a free port (printed)
token: null                  # null draws one (in the printed URL); "" for none, localhost only
serve: true                  # false: serve with `python -m torchrl_pref.labelling serve`
