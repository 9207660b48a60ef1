# Default spoken orders for human workers, one entry per action (and role where it matters).
#
# A value is a template or a list of templates; the first one whose {placeholders} are all
# present in the order's details is used, so put the most specific wording first.
# Placeholders: {addressee} {part} {location} {from} {to} {path} {partner} {base} {agent}.
# Identifiers are spoken nicely before they are filled in: storage_3 -> "storage three",
# workspace -> "the workspace" (numbered names are proper names and take no article).
# A cell overrides any entry with a `templates:` mapping in its cell file.

pick:
  - "{addressee}, please pick {part} at {location} and take it to {to}."
  - "{addressee}, please pick {part} at {location}."
place:
  - "{addressee}, please place {part} on {base} at {location}."
  - "{addressee}, please place {part} at {location}."
move:
  - "{addressee}, please carry {part} from {from} to {to} by way of {path}."
  - "{addressee}, please carry {part} from {from} to {to}."
  - "{addressee}, please go from {from} to {to}."
assemble:
  - "{addressee}, please assemble {part} on {base} at {location}."
  - "{addressee}, please assemble {part} at {location}."
cooperate.partner:
  - "{addressee}, please guide {partner} to place {part} on {base} at {location}."
  - "{addressee}, please guide {partner} to handle {part} at {location}."
  - "{addressee}, please guide {partner} at {location}."
cooperate.lead:
  - "{addressee}, please work with {partner} on {part} at {location}."
  - "{addressee}, please work with {partner} at {location}."

# For an action that has no template of its own.
default:
  - "{addressee}, please {action} {part} at {location}."

# What the HMI says back, so the worker knows what was heard.
confirm.finish: "Got it, finished."
confirm.problem: "Got it, you reported a problem. Stopping this task."
confirm.repeat: "I will repeat the order."
reprompt: "I did not hear you. Say finish when you are done, or repeat to hear the order again."
help: "Say finish when you are done, repeat to hear the order again, or problem if you cannot do it."

# When the answer sounds like a command but is not verified (a sound after the word, a word
# that sounds nearly the same), the HMI asks back instead of staying silent.
ask.finish: "Did you say finish? Say yes or no."
ask.problem: "Did you report a problem? Say yes or no."
again.finish: "Please say finish again, on its own."
again.problem: "Please say problem again, on its own."
confirm.no: "All right. Say finish when you are done."
unclear: "Sorry, I did not understand. Say yes or no."
fallback: "I cannot hear you well. Please answer on the screen or the console."
timed_out: "This order timed out. The cell plans on without it; do not finish it now, wait for the next order."
not_taken: "That finish was not taken: the order was given again elsewhere. Answer it there."

# Settings, not sentences. dialogue: per command, confirm is yes-no (ask "did you say"),
# repeat (ask for the word again) or off (ignore unverified answers), and turns is how many
# questions before the order goes to the worker screen or console.
dialogue:
  finish: {confirm: yes-no, turns: 2}
  problem: {confirm: yes-no, turns: 2}
# finish_detector: let the learned detector take a "finish" the decoder's checks leave in
# doubt, in one turn, and a doubted "yes" to "did you say finish?" (docs/speech.md, 8.).
# On since held-out set v8 saw no false finish with it (one turn 3.8 -> 33.8 %); false
# leaves only the decoder's own checks.
speech:
  backend: pocketsphinx
  voice: gmw/en-us
  finish_detector: true
